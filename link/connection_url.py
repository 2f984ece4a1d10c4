"""MAVLink connection URLs (pymavlink's syntax), parsed and checked before anything is opened.

Accepted, as ``mavutil.mavlink_connection`` takes them:

- ``udpin:HOST:PORT`` (listen), ``udpout:HOST:PORT`` (send to), ``tcp:HOST:PORT`` (connect),
  ``tcpin:HOST:PORT`` (listen); ``PORT`` in 1..65535; ``HOST`` an IPv4 address (``0.0.0.0`` listens on
  every interface), ``localhost`` or a host name (RFC 1123 labels: letters, digits, ``-``). IPv6
  literals are refused: pymavlink splits the URL at every ``:``.
- a serial device: an absolute path, ``/dev/ttyUSB0``, with an optional baud rate after a comma,
  ``/dev/ttyUSB0,57600`` (pymavlink's and MAVProxy's syntax; 115200 baud when none is given).
  ``/dev/ttyUSB0:57600`` is refused with a hint: pymavlink would read it as a UDP address.

:func:`parse_connection_url` is pure (syntax only); :func:`check_reachable` does the I/O a URL needs
before it is opened: the host name resolves, the serial device exists and is a character device.
Every error is a :class:`ConnectionUrlError` with one line that starts with the option and the URL,
e.g. ``--connect udpout:127.0.0.1:99999: port 99999 is not in 1..65535``.
"""

from __future__ import annotations

import ipaddress
import os
import re
import socket
import stat
from dataclasses import dataclass

NETWORK_SCHEMES = ("udpin", "udpout", "tcp", "tcpin")
"""The network schemes of pymavlink that this project speaks."""

SERIAL = "serial"
""":attr:`ConnectionUrl.scheme` of a serial device."""

DEFAULT_BAUD = 115200
"""pymavlink's default baud rate (``mavutil.mavlink_connection(device, baud=115200)``)."""

MAX_BAUD = 12_000_000
"""Largest baud rate accepted (above every UART's; pyserial passes any positive rate to the driver)."""

_HOST_LABEL = re.compile(r"(?!-)[A-Za-z0-9-]{1,63}(?<!-)\Z")


class ConnectionUrlError(ValueError):
    """A connection URL that cannot be used; the message starts with the option and the URL."""


@dataclass(frozen=True)
class ConnectionUrl:
    """A parsed connection URL: ``scheme`` one of :data:`NETWORK_SCHEMES` (with ``host``, ``port``) or
    :data:`SERIAL` (with ``device``, ``baud``); ``text`` is the URL as given."""

    text: str
    scheme: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = DEFAULT_BAUD

    @property
    def is_serial(self) -> bool:
        return self.scheme == SERIAL

    @property
    def pymavlink_device(self) -> str:
        """What ``mavutil.mavlink_connection`` takes as ``device`` (the baud rate goes as ``baud=``)."""
        return self.device if self.is_serial else f"{self.scheme}:{self.host}:{self.port}"


def check_port(port: int, label: str, allow_any: bool = False) -> int:
    """``port`` if it is in 1..65535 (0..65535 with ``allow_any``: 0 means any free port), else
    :class:`ConnectionUrlError` ``"{label}: port {port} is not in 1..65535"``."""
    low = 0 if allow_any else 1
    if isinstance(port, bool) or not isinstance(port, int) or not low <= port <= 65535:
        raise ConnectionUrlError(f"{label}: port {port} is not in {low}..65535")
    return port


def check_host(host: str, label: str) -> str:
    """``host`` if it is an IPv4 address or a well-formed host name, else :class:`ConnectionUrlError`."""
    if not host:
        raise ConnectionUrlError(f"{label}: no host before the port")
    try:
        ipaddress.IPv4Address(host)
        return host
    except ValueError:
        pass
    if re.fullmatch(r"[0-9.]+", host):
        raise ConnectionUrlError(f"{label}: {host!r} is not an IPv4 address")
    labels = host.rstrip(".").split(".")
    if len(host) > 253 or not all(_HOST_LABEL.match(part) for part in labels):
        raise ConnectionUrlError(f"{label}: {host!r} is not a host name or IPv4 address")
    return host


def parse_connection_url(text: str, option: str = "--connect", schemes=NETWORK_SCHEMES + (SERIAL,),
                         allow_any_port: bool = False) -> ConnectionUrl:
    """Parse a MAVLink URL (module docstring); ``schemes`` are the ones allowed here (``"serial"`` for a
    device); ``allow_any_port``: port 0 (any free one) is allowed for the listening schemes ``udpin`` and
    ``tcpin``. Raises :class:`ConnectionUrlError` naming ``option``, the URL and the problem."""
    label = f"{option} {text}"
    allowed = " or ".join(f"{s}:HOST:PORT" for s in schemes if s != SERIAL)
    if SERIAL in schemes:
        allowed += (" or " if allowed else "") + "a serial device (/dev/ttyUSB0 or /dev/ttyUSB0,57600)"
    text = text.strip() if isinstance(text, str) else text
    if not isinstance(text, str) or not text:
        raise ConnectionUrlError(f"{option}: empty URL (expected {allowed})")
    if text.startswith("/"):
        if SERIAL not in schemes:
            raise ConnectionUrlError(f"{label}: a serial device is not possible here (expected {allowed})")
        return _parse_serial(text, label)
    scheme, sep, rest = text.partition(":")
    if not sep or scheme not in schemes or scheme == SERIAL:
        raise ConnectionUrlError(f"{label}: unknown kind of link {scheme + sep!r} (expected {allowed})")
    if rest.startswith("["):
        raise ConnectionUrlError(f"{label}: IPv6 addresses are not supported (pymavlink splits the URL at ':')")
    host, sep, port_text = rest.rpartition(":")
    if not sep:
        raise ConnectionUrlError(f"{label}: expected {scheme}:HOST:PORT")
    if ":" in host:
        raise ConnectionUrlError(f"{label}: too many ':' (expected {scheme}:HOST:PORT; IPv6 is not supported)")
    if not port_text.isdigit():
        raise ConnectionUrlError(f"{label}: port {port_text!r} is not a number")
    port = check_port(int(port_text), label, allow_any=allow_any_port and scheme in ("udpin", "tcpin"))
    return ConnectionUrl(text=text, scheme=scheme, host=check_host(host, label), port=port)


def _parse_serial(text: str, label: str) -> ConnectionUrl:
    device, sep, baud_text = text.partition(",")
    if re.fullmatch(r"/.*:\d+", device) and not sep:
        path, _, baud_hint = device.rpartition(":")
        raise ConnectionUrlError(f"{label}: give the baud rate after a comma, {path},{baud_hint} "
                                 "(pymavlink would read DEVICE:BAUD as a UDP address)")
    if ":" in device:
        raise ConnectionUrlError(f"{label}: a serial device path cannot contain ':'")
    baud = DEFAULT_BAUD
    if sep:
        if not baud_text.isdigit() or not 1 <= int(baud_text) <= MAX_BAUD:
            raise ConnectionUrlError(f"{label}: baud rate {baud_text!r} is not a whole number in 1..{MAX_BAUD}")
        baud = int(baud_text)
    return ConnectionUrl(text=text, scheme=SERIAL, device=device, baud=baud)


def check_reachable(url: ConnectionUrl, option: str = "--connect") -> None:
    """The I/O before opening ``url``: a serial device must exist and be a character device; a host name
    must resolve (IPv4). Raises :class:`ConnectionUrlError`; opening errors are the opener's to report."""
    label = f"{option} {url.text}"
    if url.is_serial:
        try:
            mode = os.stat(url.device).st_mode
        except FileNotFoundError:
            raise ConnectionUrlError(f"{label}: no such serial device {url.device}") from None
        except OSError as exc:
            raise ConnectionUrlError(f"{label}: cannot read {url.device} ({exc.strerror})") from None
        if stat.S_ISDIR(mode):
            raise ConnectionUrlError(f"{label}: {url.device} is a directory, not a serial device")
        if not stat.S_ISCHR(mode):
            raise ConnectionUrlError(f"{label}: {url.device} is not a serial device (not a character device)")
        return
    try:
        socket.getaddrinfo(url.host, url.port, socket.AF_INET)
    except (socket.gaierror, UnicodeError) as exc:
        reason = exc.strerror if isinstance(exc, socket.gaierror) else str(exc)
        raise ConnectionUrlError(f"{label}: cannot resolve host {url.host!r} ({reason})") from None

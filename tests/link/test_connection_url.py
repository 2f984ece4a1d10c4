"""MAVLink connection URLs: pymavlink's syntax, checked before anything is opened."""

import os

import pytest

from dualnav.link.connection_url import (DEFAULT_BAUD, ConnectionUrl, ConnectionUrlError, check_port, check_reachable,
                                          parse_connection_url)


@pytest.mark.parametrize("text, scheme, host, port", [
    ("udpout:127.0.0.1:14600", "udpout", "127.0.0.1", 14600),
    ("udpin:0.0.0.0:14550", "udpin", "0.0.0.0", 14550),
    ("tcp:localhost:5760", "tcp", "localhost", 5760),
    ("tcpin:companion-1.lab.example:65535", "tcpin", "companion-1.lab.example", 65535),
    ("udpout:10.0.0.7:1", "udpout", "10.0.0.7", 1),
])
def test_network_urls(text, scheme, host, port):
    url = parse_connection_url(text)
    assert (url.scheme, url.host, url.port, url.is_serial) == (scheme, host, port, False)
    assert url.pymavlink_device == text


@pytest.mark.parametrize("text, problem", [
    ("udpout:127.0.0.1:99999", "--connect udpout:127.0.0.1:99999: port 99999 is not in 1..65535"),
    ("udpout:127.0.0.1:0", "port 0 is not in 1..65535"),
    ("udpout:127.0.0.1:-1", "port '-1' is not a number"),
    ("udpout:127.0.0.1:abc", "port 'abc' is not a number"),
    ("udpout:127.0.0.1", "expected udpout:HOST:PORT"),
    ("udpout::14600", "no host before the port"),
    ("udpout:300.1.1.1:14600", "'300.1.1.1' is not an IPv4 address"),
    ("udpout:bad_host!:14600", "'bad_host!' is not a host name or IPv4 address"),
    ("udpout:-x.org:14600", "is not a host name"),
    ("udpout:[::1]:14600", "IPv6 addresses are not supported"),
    ("udpout:::1:14600", "too many ':'"),
    ("http://127.0.0.1:80", "unknown kind of link 'http:'"),
    ("serial:/dev/ttyUSB0", "unknown kind of link 'serial:'"),
    ("", "empty URL"),
    ("/dev/ttyUSB0:57600", "give the baud rate after a comma, /dev/ttyUSB0,57600"),
    ("/dev/ttyUSB0,fast", "baud rate 'fast' is not a whole number"),
    ("/dev/ttyUSB0,0", "baud rate '0' is not a whole number in 1..12000000"),
])
def test_bad_urls_are_one_line_naming_the_problem(text, problem):
    with pytest.raises(ConnectionUrlError) as info:
        parse_connection_url(text)
    message = str(info.value)
    assert problem in message and "\n" not in message
    assert message.startswith("--connect")


def test_serial_devices_in_pymavlink_syntax():
    assert parse_connection_url("/dev/ttyUSB0") == ConnectionUrl("/dev/ttyUSB0", "serial", device="/dev/ttyUSB0",
                                                                 baud=DEFAULT_BAUD)
    url = parse_connection_url("/dev/ttyACM1,57600")
    assert (url.is_serial, url.device, url.baud, url.pymavlink_device) == (True, "/dev/ttyACM1", 57600, "/dev/ttyACM1")


def test_schemes_can_be_restricted_and_listening_may_ask_for_any_port():
    with pytest.raises(ConnectionUrlError, match="--gcs tcp:127.0.0.1:5760: unknown kind of link 'tcp:' "
                                                 r"\(expected udpout:HOST:PORT or udpin:HOST:PORT\)"):
        parse_connection_url("tcp:127.0.0.1:5760", "--gcs", schemes=("udpout", "udpin"))
    with pytest.raises(ConnectionUrlError, match="a serial device is not possible here"):
        parse_connection_url("/dev/ttyUSB0", "--gcs", schemes=("udpout",))
    assert parse_connection_url("udpin:127.0.0.1:0", allow_any_port=True).port == 0
    with pytest.raises(ConnectionUrlError, match="port 0 is not in 1..65535"):
        parse_connection_url("udpout:127.0.0.1:0", allow_any_port=True)


def test_port_numbers():
    assert check_port(0, "--port 0", allow_any=True) == 0
    assert check_port(65535, "--port 65535") == 65535
    with pytest.raises(ConnectionUrlError, match="^--port 70000: port 70000 is not in 0..65535$"):
        check_port(70000, "--port 70000", allow_any=True)


def test_reachable_hosts_and_devices(tmp_path):
    check_reachable(parse_connection_url("udpout:localhost:14600"))
    check_reachable(parse_connection_url("udpout:127.0.0.1:14600"))
    with pytest.raises(ConnectionUrlError, match="no such serial device /dev/ttyNOPE9"):
        check_reachable(parse_connection_url("/dev/ttyNOPE9,57600"))
    with pytest.raises(ConnectionUrlError, match="is a directory, not a serial device"):
        check_reachable(parse_connection_url(str(tmp_path)))
    regular = tmp_path / "log"
    regular.write_text("x")
    with pytest.raises(ConnectionUrlError, match="is not a serial device"):
        check_reachable(parse_connection_url(str(regular)))
    leader, follower = os.openpty()
    try:
        check_reachable(parse_connection_url(os.ttyname(follower)))
    finally:
        os.close(leader)
        os.close(follower)


def test_an_unresolvable_host_is_named():
    with pytest.raises(ConnectionUrlError, match=r"cannot resolve host 'no-such-host\.invalid'"):
        check_reachable(parse_connection_url("udpout:no-such-host.invalid:14600"))

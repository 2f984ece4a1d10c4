"""The vehicle's UDP endpoint: stray traffic cannot take the link over; garbage never spills into the next datagram."""

import socket

import pytest

from dualnav.sim.mavlink_endpoint import UdpEndpoint, mavlink, parse_udp_url

COMPANION = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
STRANGER = mavlink.MAVLink(None, srcSystem=42, srcComponent=1)


def heartbeat(mav) -> bytes:
    return mav.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4).pack(mav)


@pytest.fixture
def endpoint():
    ep = UdpEndpoint("udpin:127.0.0.1:0", 1, 1, clock=lambda: 0.0, peer_ids={(1, 191)})
    yield ep
    ep.close()


def send(payload: bytes, port: int) -> tuple[str, int]:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        s.sendto(payload, ("127.0.0.1", port))
        return s.getsockname()


def drain(endpoint, expected: int) -> list:
    import time

    out, deadline = [], time.monotonic() + 2.0
    while len(out) < expected and time.monotonic() < deadline:
        out += endpoint.poll()
        time.sleep(0.005)
    return out + endpoint.poll()


def test_only_the_companion_becomes_the_peer(endpoint):
    send(b"garbage", endpoint.port)
    send(heartbeat(STRANGER), endpoint.port)
    assert len(drain(endpoint, 1)) == 1 and endpoint.peer is None
    companion_addr = send(heartbeat(COMPANION), endpoint.port)
    assert len(drain(endpoint, 1)) == 1
    assert endpoint.peer == companion_addr
    send(heartbeat(STRANGER), endpoint.port)
    drain(endpoint, 1)
    assert endpoint.peer == companion_addr


def test_a_truncated_datagram_does_not_swallow_the_next(endpoint):
    packet = heartbeat(COMPANION)
    assert endpoint._decode(packet[:8]) == []
    assert [m.get_type() for m in endpoint._decode(packet)] == ["HEARTBEAT"]
    assert endpoint.bad_packets == 1
    assert [m.get_type() for m in endpoint._decode(packet + packet)] == ["HEARTBEAT", "HEARTBEAT"]


def test_corrupt_crc_is_counted_not_delivered(endpoint):
    packet = bytearray(heartbeat(COMPANION))
    packet[-1] ^= 0xFF
    assert endpoint._decode(bytes(packet)) == []
    assert endpoint.bad_packets == 1


@pytest.mark.parametrize("url, problem", [("udp:1.2.3.4", "expected udpin:HOST:PORT or udpout:HOST:PORT"),
                                          ("tcp:127.0.0.1:5", "expected udpin:HOST:PORT or udpout:HOST:PORT"),
                                          ("udpin:127.0.0.1:99999", "port 99999 is not in 0..65535"),
                                          ("udpout:127.0.0.1:0", "port 0 is not in 1..65535"),
                                          ("udpout:x", "expected udpout:HOST:PORT")])
def test_bad_urls_are_refused(url, problem):
    with pytest.raises(ValueError, match=problem):
        parse_udp_url(url)


def test_a_listening_url_may_ask_for_any_free_port():
    assert parse_udp_url("udpin:127.0.0.1:0") == ("udpin", "127.0.0.1", 0)

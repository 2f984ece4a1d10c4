"""A fake vehicle endpoint that keeps what the vehicle sends, and packets as the vehicle would receive them
(shared by the vehicle's unit tests)."""

from dualnav.link.contract import mavlink

#: a ground station's ids (QGroundControl's)
GCS_IDS = (255, 190)


class CapturingEndpoint:
    """Stands in for :class:`dualnav.sim.mavlink_endpoint.UdpEndpoint`: ``sent`` holds every message sent or
    forwarded."""

    def __init__(self):
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.sent = []

    def send(self, msg, stamp_ms=None):
        self.sent.append(msg)

    def forward(self, msg):
        self.sent.append(msg)


def parsed(msg, sender=GCS_IDS):
    """``msg`` packed by ``sender`` (system, component) and parsed back, as it arrives over the wire."""
    packer = mavlink.MAVLink(None, srcSystem=sender[0], srcComponent=sender[1])
    return mavlink.MAVLink(None).parse_buffer(msg.pack(packer))[0]

"""The project's one MAVLink package: every program's links go through it.

- ``url``: connection strings (``udpin:``, ``udpout:``, ``tcp:``, ``tcpin:``, ``serial:``,
  ``mem:``);
- ``transports``: UDP, TCP client and server, serial; ``memory``: the in-memory pipes of the
  in-process stack (the same bytes);
- ``crc``, ``codec``: the one CRC, framing, signing as one layer, and the incremental parser;
  ``messages``: pymavlink message objects to and from payloads;
- ``link``: ``Link``, one connection with its counters; ``dispatch``: one handler per message
  type, and link loss on sim time.

The PX4 simulator link of the plant and the autopilot (``firmware_interface.px4_sim``) frames
and parses with the same codec. Message ids, enums and bits come from pymavlink's dialect."""

from firmware_interface.mavlink.codec import (
    CRC_EXTRA,
    MESSAGES,
    PAYLOAD_LEN,
    Parser,
    Signing,
    frame,
)
from firmware_interface.mavlink.crc import crc16
from firmware_interface.mavlink.dispatch import Dispatcher, HeartbeatMonitor
from firmware_interface.mavlink.errors import LinkConfigError, LinkError, LinkLostError
from firmware_interface.mavlink.link import Link, LinkCounters, mavlink2, wall_clock
from firmware_interface.mavlink.url import ParsedUrl, parse_url, udp_peer

__all__ = [
    "CRC_EXTRA",
    "MESSAGES",
    "PAYLOAD_LEN",
    "Dispatcher",
    "HeartbeatMonitor",
    "Link",
    "LinkConfigError",
    "LinkCounters",
    "LinkError",
    "LinkLostError",
    "ParsedUrl",
    "Parser",
    "Signing",
    "crc16",
    "frame",
    "mavlink2",
    "parse_url",
    "udp_peer",
    "wall_clock",
]

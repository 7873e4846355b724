"""The project's one MAVLink codec: CRC (`crc`), framing, signing and the incremental parser
(`codec`), and pymavlink message objects to and from payloads (`messages`).

Every program goes through it: `firmware_interface.link.Link` (all MAVLink links of the
companion, the autopilot and the plant's clients), `firmware_interface.px4_sim` (the PX4
simulator link of the plant and the autopilot) and the autopilot's stream framing."""

from firmware_interface.mavlink.codec import (
    CRC_EXTRA,
    MESSAGES,
    PAYLOAD_LEN,
    Parser,
    Signing,
    frame,
)
from firmware_interface.mavlink.crc import crc16

__all__ = ["CRC_EXTRA", "MESSAGES", "PAYLOAD_LEN", "Parser", "Signing", "crc16", "frame"]

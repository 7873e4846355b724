"""udt-autopilot has no MAVLink FTP: each request gets a NAK with ERR_UnknownCommand at once
(https://mavlink.io/en/services/ftp.html), so a ground station's FTP parameter download
(MAVProxy, QGroundControl) falls back to PARAM_REQUEST_LIST instead of waiting out its retries.
The requests are built with pymavlink's own FTP operations."""

from __future__ import annotations

import struct
from collections.abc import Iterator
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mav
from pymavlink.mavftp import FtpError
from pymavlink.mavftp_op import FTP_OP, OP_Nack, OP_OpenFileRO

from firmware_interface.autopilot import offboard_api as oa
from firmware_interface.autopilot.app import Autopilot
from firmware_interface.mavlink import Link
from firmware_interface.scenario import load_case


@pytest.fixture
def server() -> Iterator[tuple[oa.OffboardServer, list[Any]]]:
    ap = Autopilot(load_case(3))
    link = Link("udpout:127.0.0.1:9", source_system=1, source_component=1)
    sent: list[Any] = []
    link.send = sent.append  # type: ignore[method-assign]
    yield oa.OffboardServer(ap, link, {}, "gcs"), sent
    link.close()
    ap.close()


def _ftp(target_system: int, opcode: int, seq: int = 41, session: int = 0) -> Any:
    op = FTP_OP(seq, session, opcode, 17, 0, 0, 0, bytearray(b"@PARAM/param.pck"))
    m = mav.MAVLink_file_transfer_protocol_message(
        0, target_system, 1, list(bytes(op.pack()).ljust(251, b"\x00"))
    )
    m._header = mav.MAVLink_header(m.id, srcSystem=255, srcComponent=190)
    return m


def test_an_ftp_request_is_answered_with_a_nak_to_its_sender(server) -> None:
    srv, sent = server
    srv._on_file_transfer(_ftp(1, OP_OpenFileRO))
    assert len(sent) == 1 and srv.ftp_refused == 1
    reply = sent[0]
    assert (reply.target_system, reply.target_component) == (255, 190)
    # the header as mavlink.io lays it out: seq, session, opcode, size, req_opcode, burst, pad, offset
    seq, _, opcode, size, req_opcode, _, _, _ = struct.unpack(
        "<HBBBBBBI", bytes(reply.payload[:12])
    )
    assert (seq, opcode, req_opcode, size) == (42, OP_Nack, OP_OpenFileRO, 1)
    assert reply.payload[12] == FtpError.UnknownCommand


def test_ftp_for_another_system_and_ftp_replies_get_no_answer(server) -> None:
    srv, sent = server
    srv._on_file_transfer(_ftp(7, OP_OpenFileRO))  # another vehicle's
    srv._on_file_transfer(_ftp(1, OP_Nack))  # a reply, as a second server would send
    assert sent == [] and srv.ftp_refused == 0

"""The autopilot's end of the PX4 simulator protocol (PROTOCOLS.md section 1).

Connects to the plant's TCP server as PX4 does (retrying until it listens), sends PX4's opening
HEARTBEAT (type 0, autopilot 12) and SET_MESSAGE_INTERVAL(HIL_STATE_QUATERNION, 20000 us), reads
frames with ``firmware_interface.px4_sim.FrameParser`` and answers with HIL_ACTUATOR_CONTROLS
from the ``px4_sim`` packer. A raw socket rather than ``Link``: this is the hottest path of the
autopilot, and HIL_SENSOR is decoded with one precomputed ``struct`` unpack instead of building
a pymavlink message object.

Wall clock: only the connect retry loop reads it (allowed in link code, STYLE.md).
"""

from __future__ import annotations

import socket
import struct
import time

from pymavlink.dialects.v20 import common as mav

from firmware_interface.link import parse_url, wall_clock
from firmware_interface.px4_sim import (
    HIL_ACTUATOR_CONTROLS_LOCKSTEP,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    MODE_FLAG_SAFETY_ARMED,
    Frame,
    FrameParser,
    MavlinkPacker,
)
from firmware_interface.px4_sim import crc16_mcrf4xx as _crc_wrapped

try:  # the C CRC directly: the px4_sim wrapper costs a Python call per use on the hot path
    from fastcrc.crc16 import mcrf4xx as crc16_mcrf4xx
except ImportError:  # pragma: no cover - fastcrc ships with pymavlink's usual installs
    crc16_mcrf4xx = _crc_wrapped  # type: ignore[assignment]

__all__ = ["SimClosedError", "SimConnectError", "SimConnection"]

MSG_HIL_STATE_QUATERNION = 115
# Truth is only compared with the estimate at the 50 Hz record rate: asking for more costs the
# plant a message per tick it packs and the autopilot one it parses.
HIL_STATE_INTERVAL_US = 20_000
_MAV_TYPE_GENERIC = mav.MAV_TYPE_GENERIC
_MAV_AUTOPILOT_PX4 = mav.MAV_AUTOPILOT_PX4
_MAV_MODE_FLAG_CUSTOM = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
_RETRY_S = 0.05


# The plant's messages (PROTOCOLS.md section 1): msgid -> (CRC_EXTRA byte, full payload length)
_FAST: dict[int, tuple[bytes, int]] = {
    cls.id: (bytes((cls.crc_extra,)), struct.calcsize(cls.unpacker.format))
    for cls in (
        mav.MAVLink_hil_sensor_message,
        mav.MAVLink_hil_gps_message,
        mav.MAVLink_hil_state_quaternion_message,
        mav.MAVLink_named_value_float_message,
        mav.MAVLink_odometry_message,
        mav.MAVLink_heartbeat_message,
        mav.MAVLink_command_ack_message,
    )
}


_PAD = [bytes(k) for k in range(256)]  # zero padding by length (a payload is < 256 bytes)
_new_tuple = tuple.__new__


class SimConnectError(ConnectionError):
    """The plant's TCP server did not accept a connection in time."""


class SimClosedError(ConnectionError):
    """The plant closed the simulator connection."""


_ACT = mav.MAVLink_hil_actuator_controls_message
_ACT_LEN = struct.calcsize(_ACT.unpacker.format)
_ACT_CRC_EXTRA = bytes((_ACT.crc_extra,))
# The MAVLink 2 header after STX (len, incompat, compat, seq, sysid, compid, msgid) and the
# payload in one packer: one pack call per frame.
_ACT_BODY = struct.Struct("<BBBBBBHB" + _ACT.unpacker.format.lstrip("<"))
_ACT_ID_LO, _ACT_ID_HI = _ACT.id & 0xFFFF, _ACT.id >> 16


def pack_actuator_controls(
    packer: MavlinkPacker, time_usec: int, controls: list[float], armed: bool
) -> bytes:
    """HIL_ACTUATOR_CONTROLS frame, the hot-path way: mode (the last wire byte) is never 0, so
    MAVLink 2 trailing-zero truncation never applies and the header is fixed."""
    mode = 1 | MODE_FLAG_SAFETY_ARMED if armed else 1
    seq = packer.seq
    packer.seq = (seq + 1) & 0xFF
    body = _ACT_BODY.pack(
        _ACT_LEN, 0, 0, seq, packer.sysid, packer.compid, _ACT_ID_LO, _ACT_ID_HI,
        time_usec, HIL_ACTUATOR_CONTROLS_LOCKSTEP, *controls, mode,
    )  # fmt: skip
    # X.25 is a running CRC: over body + crc_extra in one call = body, then crc_extra
    return b"\xfd" + body + crc16_mcrf4xx(body + _ACT_CRC_EXTRA).to_bytes(2, "little")


class SimConnection:
    def __init__(self, url: str, sysid: int = 1, compid: int = 1) -> None:
        u = parse_url(url)
        if u.kind != "tcp":
            raise SimConnectError(
                f"--sim must be tcp:HOST:PORT (PX4 simulator protocol), got {url!r}"
            )
        self.host, self.port = u.host, int(u.port)
        self.url = url
        self.sock: socket.socket | None = None
        self.parser = FrameParser()
        self._rest = b""
        self.packer = MavlinkPacker(sysid, compid)
        self.sent = 0
        self.received = 0

    def connect(self, timeout_s: float) -> None:
        """Retry until the plant listens (PX4 retries its connect the same way)."""
        deadline = wall_clock() + timeout_s
        last: OSError | None = None
        while True:
            try:
                s = socket.create_connection((self.host, self.port), timeout=1.0)
                break
            except OSError as exc:
                last = exc
                if wall_clock() >= deadline:
                    raise SimConnectError(
                        f"no simulator listening on tcp:{self.host}:{self.port} after "
                        f"{timeout_s:.0f} s ({last})"
                    ) from None
                time.sleep(_RETRY_S)  # connect retry pacing, not synchronisation
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        s.setblocking(False)
        self.sock = s
        self.send_opening()

    def send_opening(self) -> None:
        p = self.packer
        hb = p.heartbeat(_MAV_TYPE_GENERIC, _MAV_AUTOPILOT_PX4, _MAV_MODE_FLAG_CUSTOM, 0, 0)
        cmd = p.command_long(
            0, 0, MAV_CMD_SET_MESSAGE_INTERVAL, (MSG_HIL_STATE_QUATERNION, HIL_STATE_INTERVAL_US)
        )
        self._write(hb + cmd)

    def fileno(self) -> int:
        assert self.sock is not None
        return self.sock.fileno()

    def read(self) -> list[Frame]:
        """Every complete frame received so far (non-blocking); raises SimClosedError on EOF."""
        assert self.sock is not None
        chunks: list[bytes] = []
        while True:
            try:
                data = self.sock.recv(1 << 16)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionResetError:
                raise SimClosedError("the simulator closed the connection (reset)") from None
            except OSError as exc:
                raise SimClosedError(f"simulator connection failed: {exc}") from None
            if not data:
                if chunks:
                    break  # deliver what came before the close first
                raise SimClosedError("the simulator closed the connection")
            chunks.append(data)
            if len(data) < (1 << 16):
                break
        if not chunks:
            return []
        frames = self._split(b"".join(chunks) if len(chunks) > 1 else chunks[0])
        self.received += len(frames)
        return frames

    def _split(self, data: bytes) -> list[Frame]:
        """Frames of the well-formed stream the plant sends, fast; anything unusual (garbage,
        a bad CRC, an unknown or signed frame) goes to px4_sim.FrameParser, which resyncs and
        counts it. An incomplete frame at the end waits for the next read."""
        parser = self.parser
        if getattr(parser, "_buf", b""):  # the parser holds part of a frame: it goes on
            return parser.feed(data)
        if self._rest:
            data = self._rest + data
            self._rest = b""
        out: list[Frame] = []
        i, n = 0, len(data)
        fast = _FAST
        while n - i >= 12:
            if data[i] != 0xFD or data[i + 2] & 1:
                break
            plen = data[i + 1]
            end = i + 10 + plen
            if end + 2 > n:
                self._rest = data[i:]
                return out
            msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
            info = fast.get(msgid)
            if info is None:
                break
            extra, full = info
            # X.25 is a running CRC: over body + crc_extra in one call = body, then crc_extra
            if crc16_mcrf4xx(data[i + 1 : end] + extra) != (data[end] | (data[end + 1] << 8)):
                break
            payload = data[i + 10 : end]
            if plen < full:
                payload += _PAD[full - plen]  # MAVLink 2 trailing-zero truncation undone
            # tuple.__new__: the named tuple's generated __new__ is a Python-level call
            out.append(_new_tuple(Frame, (msgid, data[i + 5], data[i + 6], payload)))
            i = end + 2
        if i < n:
            if n - i < 12 and data[i] == 0xFD:
                self._rest = data[i:]
            else:
                out.extend(parser.feed(data[i:]))
        return out

    def send_actuators(self, time_usec: int, controls: list[float], armed: bool) -> None:
        self._write(pack_actuator_controls(self.packer, time_usec, controls, armed))
        self.sent += 1

    def _write(self, data: bytes) -> None:
        assert self.sock is not None
        try:  # the usual case: the whole frame goes in one send (no memoryview, no loop)
            n = self.sock.send(data)
        except (BlockingIOError, InterruptedError):
            n = 0  # nothing written: the loop below waits and retries
        except OSError as exc:
            raise SimClosedError(f"simulator connection failed: {exc}") from None
        if n == len(data):
            return
        view = memoryview(data)[n:]
        while view:
            try:
                n = self.sock.send(view)
            except (BlockingIOError, InterruptedError):
                # The plant reads every tick; a full buffer clears within microseconds.
                import select

                select.select([], [self.sock], [], 1.0)
                continue
            except OSError as exc:
                raise SimClosedError(f"simulator connection failed: {exc}") from None
            view = view[n:]

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

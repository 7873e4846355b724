"""The autopilot's end of the PX4 simulator protocol (PROTOCOLS.md section 1).

Connects to the plant's TCP server as PX4 does (retrying until it listens), sends PX4's opening
HEARTBEAT (type 0, autopilot 12) and SET_MESSAGE_INTERVAL(HIL_STATE_QUATERNION, 20000 us), reads
frames with ``firmware_interface.px4_sim.FrameParser`` (the project's one MAVLink parser) and
answers with HIL_ACTUATOR_CONTROLS from the ``px4_sim`` packer. A raw socket rather than
``Link``: this is the hottest path of the autopilot, and HIL_SENSOR is decoded with one
precomputed ``struct`` unpack instead of building a pymavlink message object.

Wall clock: only the connect retry loop reads it (allowed in link code, STYLE.md).
"""

from __future__ import annotations

import socket
import time
from typing import Any

from pymavlink.dialects.v20 import common as mav

from firmware_interface.mavlink import parse_url, wall_clock
from firmware_interface.px4_sim import (
    HIL_ACTUATOR_CONTROLS_LOCKSTEP,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    MODE_FLAG_SAFETY_ARMED,
    Frame,
    FrameParser,
    MavlinkPacker,
)

__all__ = ["SimClosedError", "SimConnectError", "SimConnection"]

MSG_HIL_STATE_QUATERNION = 115
# Truth is only compared with the estimate at the 50 Hz record rate: asking for more costs the
# plant a message per tick it packs and the autopilot one it parses.
HIL_STATE_INTERVAL_US = 20_000
_MAV_TYPE_GENERIC = mav.MAV_TYPE_GENERIC
_MAV_AUTOPILOT_PX4 = mav.MAV_AUTOPILOT_PX4
_MAV_MODE_FLAG_CUSTOM = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
_RETRY_S = 0.05


class SimConnectError(ConnectionError):
    """The plant's TCP server did not accept a connection in time."""


class SimClosedError(ConnectionError):
    """The plant closed the simulator connection."""


def pack_actuator_controls(
    packer: MavlinkPacker, time_usec: int, controls: list[float], armed: bool
) -> bytes:
    """The lockstep HIL_ACTUATOR_CONTROLS frame of this tick (mode 1, armed or not)."""
    mode = 1 | MODE_FLAG_SAFETY_ARMED if armed else 1
    return packer.hil_actuator_controls(time_usec, controls, mode, HIL_ACTUATOR_CONTROLS_LOCKSTEP)


class SimConnection:
    def __init__(self, url: str, sysid: int = 1, compid: int = 1) -> None:
        u = parse_url(url)
        if u.kind not in ("tcp", "mem"):
            raise SimConnectError(
                f"--sim must be tcp:HOST:PORT (PX4 simulator protocol), got {url!r}"
            )
        self.host, self.port = u.host, int(u.port)
        self.url = url
        self.sock: socket.socket | None = None
        self.parser = FrameParser()
        self.packer = MavlinkPacker(sysid, compid)
        self.sent = 0
        self.received = 0
        #: why a send failed (the plant closed first): the tick that sent it is still finished
        #: (its telemetry and records, the same whenever the plant's close came), and the next
        #: read reports the end
        self.lost: str | None = None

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

    def attach(self, sock: Any) -> None:
        """Use a connected socket: an in-process ``mavlink.memory.MemorySocket``."""
        self.sock = sock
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
            if self.lost is not None:
                raise SimClosedError(self.lost)
            return []
        frames = self._split(b"".join(chunks) if len(chunks) > 1 else chunks[0])
        self.received += len(frames)
        return frames

    def _split(self, data: bytes) -> list[Frame]:
        """The frames of the next chunk of the stream (the codec's parser: resyncs and counts
        anything unusual; an incomplete frame at the end waits for the next read)."""
        return self.parser.feed(data)

    def send_actuators(self, time_usec: int, controls: list[float], armed: bool) -> None:
        self._write(pack_actuator_controls(self.packer, time_usec, controls, armed))
        self.sent += 1

    def _write(self, data: bytes) -> None:
        assert self.sock is not None
        if self.lost is not None:
            return
        try:  # the usual case: the whole frame goes in one send (no memoryview, no loop)
            n = self.sock.send(data)
        except (BlockingIOError, InterruptedError):
            n = 0  # nothing written: the loop below waits and retries
        except OSError as exc:
            self.lost = f"simulator connection failed: {exc}"
            return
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
                self.lost = f"simulator connection failed: {exc}"
                return
            view = view[n:]

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

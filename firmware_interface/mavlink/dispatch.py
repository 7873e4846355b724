"""Dispatch of received messages to one handler per type, and link loss on sim time."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

from firmware_interface.mavlink.codec import MESSAGES
from firmware_interface.mavlink.errors import LinkConfigError

__all__ = ["Dispatcher", "Handler", "HeartbeatMonitor"]


Handler = Callable[[Any], object]


class Dispatcher:
    """One handler per message type, PX4 SimulatorMavlink style: every message goes to its
    handler; messages without one are counted per type in `unhandled`."""

    def __init__(self) -> None:
        self._handlers: dict[str, Handler] = {}
        self.unhandled: dict[str, int] = {}
        self.handled = 0

    def on(self, msg_type: str, handler: Handler, *, replace: bool = False) -> None:
        """Register handler(msg) for msg_type (e.g. "HEARTBEAT")."""
        name = msg_type.upper()
        if name not in _MSG_NAMES:
            raise LinkConfigError(f"Dispatcher.on: {msg_type!r} is not a MAVLink common message")
        if name in self._handlers and not replace:
            raise LinkConfigError(f"Dispatcher.on: {name} already has a handler")
        self._handlers[name] = handler

    def handler(self, msg_type: str) -> Handler | None:
        return self._handlers.get(msg_type.upper())

    @property
    def types(self) -> list[str]:
        """The message types with a handler, sorted."""
        return sorted(self._handlers)

    def dispatch(self, msgs: Iterable[Any]) -> None:
        handlers = self._handlers
        n = 0  # handled, added once (also when a handler raises: it counted before its call)
        try:
            for m in msgs:
                h = handlers.get(m._type)
                if h is None:
                    t = m._type
                    self.unhandled[t] = self.unhandled.get(t, 0) + 1
                else:
                    n += 1
                    h(m)
        finally:
            self.handled += n


_MSG_NAMES = frozenset(cls.msgname for cls in MESSAGES.values())


class HeartbeatMonitor:
    """Link-loss detection on sim time (integer microseconds), never on the wall clock.

    `lost(t_us)` is True once a heartbeat has been seen and none arrived for more than
    timeout_us; before the first heartbeat the link is "not yet up", not "lost" (see `seen`)."""

    __slots__ = ("last_us", "timeout_us")

    def __init__(self, timeout_us: int) -> None:
        if timeout_us <= 0:
            raise LinkConfigError(f"HeartbeatMonitor timeout_us must be > 0, got {timeout_us}")
        self.timeout_us = int(timeout_us)
        self.last_us: int | None = None

    @property
    def seen(self) -> bool:
        return self.last_us is not None

    def feed(self, t_us: int) -> None:
        """A heartbeat arrived at sim time t_us."""
        if self.last_us is None or t_us > self.last_us:
            self.last_us = t_us

    def lost(self, t_us: int) -> bool:
        return self.last_us is not None and t_us - self.last_us > self.timeout_us

    def alive(self, t_us: int) -> bool:
        return self.last_us is not None and t_us - self.last_us <= self.timeout_us

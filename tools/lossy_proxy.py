#!/usr/bin/env python3
"""Fault-injection UDP proxy: seeded datagram loss and uniform jitter between two loopback
endpoints, both directions, for a bounded time (issue 4 / issue 6 fault tests).

    .venv/bin/python tools/lossy_proxy.py --listen 127.0.0.1:P --to 127.0.0.1:Q \\
        --loss 0.1 --jitter-ms 20 [--delay-ms 0] --seed 1 [--duration 60]

A sender that would talk to Q talks to P instead. Datagrams arriving on P ("up") are forwarded
to Q from the proxy's own socket; datagrams Q sends back to that socket ("down") are forwarded to
the last address that sent to P, so MAVLink's "reply to the last sender" rule (udpin) holds on
both sides. Each datagram is dropped with probability `loss`, otherwise held for
`delay_ms + U(0, jitter_ms)` milliseconds in a delay queue (so jitter reorders, as a network
would). Decisions come from one seeded numpy Generator per direction, drawn once per datagram in
arrival order, so a given seed and traffic give the same drops. The first stdout line says where
it listens; at exit (end of --duration, SIGTERM or Ctrl-C) it prints its counters as JSON.

Wall clock: this is a pacing tool; it uses time.monotonic for the delay queue.
"""

from __future__ import annotations

import argparse
import heapq
import json
import select
import signal
import socket
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from types import FrameType
from typing import Any

import numpy as np

__all__ = ["DirectionStats", "LossyProxy", "main", "parse_hostport"]

MAX_DURATION_S = 24 * 3600.0  # a forgotten proxy must end by itself
_RCVBUF = 4 * 1024 * 1024
_IDLE_WAKE_S = 0.05  # how often an idle loop checks for stop()


@dataclass
class DirectionStats:
    """Counters of one direction ("up": listen -> to, "down": to -> last client)."""

    received: int = 0
    dropped: int = 0
    forwarded: int = 0
    overflow: int = 0  # delay queue full: dropped without drawing
    no_peer: int = 0  # "down" datagrams before any client sent anything
    send_errors: int = 0
    delay_sum_s: float = 0.0  # actual hold time (forward time - arrival), forwarded datagrams
    delay_max_s: float = 0.0
    # Per datagram in arrival order, when recording: scheduled hold in s, or None if dropped.
    scheduled_s: list[float | None] = field(default_factory=list, repr=False)

    @property
    def delay_mean_s(self) -> float:
        return self.delay_sum_s / self.forwarded if self.forwarded else 0.0

    def summary(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("scheduled_s")
        d["delay_mean_ms"] = round(self.delay_mean_s * 1e3, 3)
        d["delay_max_ms"] = round(self.delay_max_s * 1e3, 3)
        del d["delay_sum_s"], d["delay_max_s"]
        return d


def parse_hostport(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return (host or "127.0.0.1", int(port))


class LossyProxy:
    """The proxy as an object: construct (binds at once), then `run()` in this thread or
    `start()` a background thread and `stop()` it."""

    def __init__(
        self,
        listen: tuple[str, int],
        to: tuple[str, int],
        *,
        loss: float = 0.0,
        jitter_ms: float = 0.0,
        delay_ms: float = 0.0,
        seed: int = 0,
        max_queue: int = 100_000,
        record: bool = False,
    ) -> None:
        if not 0.0 <= loss <= 1.0:
            raise ValueError(f"loss must be a probability in [0, 1], got {loss}")
        if jitter_ms < 0 or delay_ms < 0:
            raise ValueError(f"jitter_ms and delay_ms must be >= 0, got {jitter_ms}, {delay_ms}")
        if max_queue < 1:
            raise ValueError(f"max_queue must be >= 1, got {max_queue}")
        self.loss = float(loss)
        self.jitter_s = jitter_ms * 1e-3
        self.delay_s = delay_ms * 1e-3
        self.max_queue = max_queue
        self.record = record
        self.to = to
        # Independent streams per direction: the up drop pattern must not depend on how the
        # down traffic interleaves with it.
        up_seq, down_seq = np.random.SeedSequence(seed).spawn(2)
        self._rng = {"up": np.random.default_rng(up_seq), "down": np.random.default_rng(down_seq)}
        self.stats = {"up": DirectionStats(), "down": DirectionStats()}
        self.front = self._socket(listen)
        self.back = self._socket(("127.0.0.1" if to[0] in ("127.0.0.1", "localhost") else "", 0))
        self.client: Any = None
        self._queue: list[tuple[float, int, str, bytes, float]] = []
        self._n = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @staticmethod
    def _socket(addr: tuple[str, int]) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RCVBUF)
            s.bind(addr)
        except OSError:
            s.close()
            raise
        s.setblocking(False)
        return s

    @property
    def listen_address(self) -> tuple[str, int]:
        a = self.front.getsockname()
        return (str(a[0]), int(a[1]))

    @property
    def forward_address(self) -> tuple[str, int]:
        """The proxy's own socket towards `to` (the peer at `to` sees datagrams from here)."""
        a = self.back.getsockname()
        return (str(a[0]), int(a[1]))

    @property
    def pending(self) -> int:
        return len(self._queue)

    def _admit(self, direction: str, data: bytes, now: float) -> None:
        st = self.stats[direction]
        st.received += 1
        if len(self._queue) >= self.max_queue:
            st.overflow += 1
            if self.record:
                st.scheduled_s.append(None)
            return
        rng = self._rng[direction]
        # Always draw both numbers so the stream of decisions depends only on arrival order.
        drop = rng.random() < self.loss
        hold = self.delay_s + self.jitter_s * rng.random()
        if drop:
            st.dropped += 1
            if self.record:
                st.scheduled_s.append(None)
            return
        if self.record:
            st.scheduled_s.append(hold)
        self._n += 1
        heapq.heappush(self._queue, (now + hold, self._n, direction, data, now))

    def _release(self, now: float) -> None:
        q = self._queue
        while q and q[0][0] <= now:
            _, _, direction, data, arrived = heapq.heappop(q)
            st = self.stats[direction]
            if direction == "up":
                sock, dest = self.back, self.to
            else:
                sock, dest = self.front, self.client
            try:
                sock.sendto(data, dest)
            except OSError:  # peer not listening (ICMP unreachable) or buffer full
                st.send_errors += 1
                continue
            sent = time.monotonic()
            st.forwarded += 1
            held = sent - arrived
            st.delay_sum_s += held
            if held > st.delay_max_s:
                st.delay_max_s = held

    def _drain(self, sock: socket.socket, direction: str) -> None:
        while True:
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionRefusedError:
                continue  # ICMP from an earlier send; not a datagram
            now = time.monotonic()
            if direction == "up":
                self.client = addr
            elif self.client is None:
                self.stats["down"].received += 1
                self.stats["down"].no_peer += 1
                continue
            self._admit(direction, data, now)

    def run(self, duration_s: float) -> dict[str, DirectionStats]:
        """Proxy until duration_s (wall clock, capped at MAX_DURATION_S) passed or stop()."""
        end = time.monotonic() + min(float(duration_s), MAX_DURATION_S)
        socks = [self.front, self.back]
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= end:
                break
            self._release(now)
            timeout = min(end - now, _IDLE_WAKE_S)
            if self._queue:
                timeout = max(0.0, min(timeout, self._queue[0][0] - now))
            readable, _, _ = select.select(socks, [], [], timeout)
            for s in readable:
                self._drain(s, "up" if s is self.front else "down")
        return self.stats

    def start(self, duration_s: float = 60.0) -> None:
        self._thread = threading.Thread(
            target=self.run, args=(duration_s,), name="lossy-proxy", daemon=True
        )
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def close(self) -> None:
        self.stop()
        self.front.close()
        self.back.close()

    def __enter__(self) -> LossyProxy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def summary(self) -> dict[str, Any]:
        return {
            "loss": self.loss,
            "jitter_ms": self.jitter_s * 1e3,
            "delay_ms": self.delay_s * 1e3,
            "pending": self.pending,
            **{k: v.summary() for k, v in self.stats.items()},
        }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--listen", type=parse_hostport, required=True, help="HOST:PORT to bind")
    ap.add_argument("--to", type=parse_hostport, required=True, help="HOST:PORT to forward to")
    ap.add_argument("--loss", type=float, default=0.0, help="drop probability per datagram")
    ap.add_argument("--jitter-ms", type=float, default=0.0, help="uniform extra delay 0..J ms")
    ap.add_argument("--delay-ms", type=float, default=0.0, help="fixed delay added to all")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=60.0, help="run time, s (wall clock)")
    args = ap.parse_args(argv)
    if not 0 < args.duration <= MAX_DURATION_S:
        ap.error(f"--duration must be in (0, {MAX_DURATION_S:g}] s")
    try:
        proxy = LossyProxy(
            args.listen, args.to, loss=args.loss, jitter_ms=args.jitter_ms,
            delay_ms=args.delay_ms, seed=args.seed,
        )  # fmt: skip
    except (OSError, ValueError) as exc:
        print(f"lossy_proxy: {exc}", file=sys.stderr)
        return 2

    def on_signal(_sig: int, _frame: FrameType | None) -> None:
        proxy._stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    h, p = proxy.listen_address
    print(
        f"lossy_proxy: listening on udp:{h}:{p} -> udp:{args.to[0]}:{args.to[1]} "
        f"(loss {args.loss:g}, jitter {args.jitter_ms:g} ms, delay {args.delay_ms:g} ms, "
        f"seed {args.seed})",
        flush=True,
    )
    try:
        proxy.run(args.duration)
    finally:
        print(json.dumps(proxy.summary()), flush=True)
        proxy.front.close()
        proxy.back.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())

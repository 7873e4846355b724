"""tools/lossy_proxy.py: measured loss and delay match the settings (issue 4 / 6 fault tests).

Real UDP sockets on 127.0.0.1. The sender stamps each datagram with its index and send time
(monotonic clock of this process); the receiver measures what arrived and when."""

from __future__ import annotations

import json
import math
import select
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
from scipy import stats

from firmware_interface.mavlink import Link
from tests.helpers.tools import load_tool

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
TOOL = ROOT / "tools" / "lossy_proxy.py"
WAIT_S = 10.0  # wall-clock bound for the proxy to catch up on a loaded 2-core machine
STAMP = struct.Struct("<Id")  # index, send time (s)


lp = load_tool("lossy_proxy")


def _udp(bind: tuple[str, int] = ("127.0.0.1", 0)) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
    s.bind(bind)
    s.setblocking(False)
    return s


def _drain(sock: socket.socket, into: dict[int, float], timeout: float) -> None:
    r, _, _ = select.select([sock], [], [], timeout)
    while r:
        try:
            data, _ = sock.recvfrom(2048)
        except BlockingIOError:
            return
        k, t_sent = STAMP.unpack_from(data)
        into[k] = time.monotonic() - t_sent


def _send_through(proxy: object, rx: socket.socket, n: int, batch: int = 25) -> dict[int, float]:
    """Send n stamped datagrams via the proxy to rx; return {index: end-to-end delay s} in
    arrival order.

    Sent in batches, each only after the proxy has taken in the previous one, so no datagram is
    lost in a socket buffer (that would be loss the proxy did not decide)."""
    tx = _udp()
    got: dict[int, float] = {}
    up = proxy.stats["up"]  # type: ignore[attr-defined]
    dest = proxy.listen_address  # type: ignore[attr-defined]
    try:
        deadline = time.monotonic() + WAIT_S
        for k in range(n):
            tx.sendto(STAMP.pack(k, time.monotonic()) + bytes(40), dest)
            if (k + 1) % batch == 0 or k == n - 1:
                while up.received < k + 1:
                    assert time.monotonic() < deadline, "proxy stopped taking datagrams"
                    _drain(rx, got, 0.002)
        while up.forwarded + up.dropped + up.send_errors < n or proxy.pending:  # type: ignore[attr-defined]
            assert time.monotonic() < deadline, "proxy did not release its queue"
            _drain(rx, got, 0.005)
        while len(got) < up.forwarded:
            assert time.monotonic() < deadline, "forwarded datagrams did not arrive"
            _drain(rx, got, 0.005)
    finally:
        tx.close()
    return got


N = 2000
LOSS = 0.2
JITTER_MS = 20.0


@pytest.fixture(scope="module")
def lossy_run() -> tuple[object, dict[int, float]]:
    rx = _udp()
    with lp.LossyProxy(
        ("127.0.0.1", 0), rx.getsockname(), loss=LOSS, jitter_ms=JITTER_MS, seed=1, record=True
    ) as proxy:
        proxy.start(duration_s=60)
        got = _send_through(proxy, rx, N)
        proxy.stop()
    rx.close()
    return proxy, got


def test_loss_rate_matches_setting(lossy_run: tuple[object, dict[int, float]]) -> None:
    proxy, got = lossy_run
    up = proxy.stats["up"]  # type: ignore[attr-defined]
    assert up.received == N and up.overflow == 0 and up.send_errors == 0
    assert len(got) == up.forwarded == N - up.dropped  # loopback lost nothing the proxy kept
    measured = 1.0 - len(got) / N
    print(f"\nmeasured loss {measured:.4f} (setting {LOSS})")
    # Binomial: sigma = sqrt(p (1 - p) / N) = 0.0089; 4.5 sigma makes a false failure ~1e-5.
    sigma = math.sqrt(LOSS * (1 - LOSS) / N)
    assert abs(measured - LOSS) < 4.5 * sigma, measured
    # which datagrams were dropped is exactly what the proxy recorded
    kept = {k for k, s in enumerate(up.scheduled_s) if s is not None}
    assert set(got) == kept


def test_delays_match_uniform_jitter(lossy_run: tuple[object, dict[int, float]]) -> None:
    proxy, got = lossy_run
    up = proxy.stats["up"]  # type: ignore[attr-defined]
    sched = {k: s for k, s in enumerate(up.scheduled_s) if s is not None}
    values = list(sched.values())
    jitter_s = JITTER_MS * 1e-3
    assert min(values) >= 0.0 and max(values) <= jitter_s
    # The scheduled holds are U(0, J): Kolmogorov-Smirnov against that law.
    assert stats.kstest(values, "uniform", args=(0.0, jitter_s)).pvalue > 1e-3
    # Mean of U(0, J) is J / 2 with sigma J / sqrt(12 n): 0.14 ms for 1600 samples; 4.5 sigma.
    n = len(values)
    assert abs(sum(values) / n - jitter_s / 2) < 4.5 * jitter_s / math.sqrt(12 * n)
    # Each datagram arrived no earlier than its scheduled hold (1 us slack for the clock) ...
    late = [got[k] - sched[k] for k in got]
    assert min(late) > -1e-6
    # ... and, on average, not much later: the proxy is a Python select loop sharing two cores
    # with the test (and the GIL with it), so 5 ms of median overhead is the stated bound.
    late.sort()
    print(
        f"\nscheduled hold mean {sum(values) / n * 1e3:.2f} ms (setting U(0, {JITTER_MS:g}) ms);"
        f" lateness median {late[len(late) // 2] * 1e3:.3f} ms, max {late[-1] * 1e3:.3f} ms"
    )
    assert late[len(late) // 2] < 5e-3, late[len(late) // 2]
    # jitter larger than the send spacing reorders, as a real network does (got is in
    # arrival order)
    assert list(got) != sorted(got)


def test_same_seed_same_drops_different_seed_different() -> None:
    def drops(seed: int) -> list[int]:
        rx = _udp()
        with lp.LossyProxy(
            ("127.0.0.1", 0), rx.getsockname(), loss=0.3, seed=seed, record=True
        ) as proxy:
            proxy.start(duration_s=60)
            _send_through(proxy, rx, 300)
            proxy.stop()
            rx.close()
            return [k for k, s in enumerate(proxy.stats["up"].scheduled_s) if s is None]

    a, b, c = drops(7), drops(7), drops(8)
    assert a == b
    assert a != c
    assert 0 < len(a) < 300


def test_both_directions_reply_reaches_the_client() -> None:
    server = _udp()
    client = _udp()
    with lp.LossyProxy(("127.0.0.1", 0), server.getsockname(), seed=0) as proxy:
        proxy.start(duration_s=60)
        try:
            for k in range(50):
                client.sendto(b"ping%d" % k, proxy.listen_address)
            echoed = 0
            deadline = time.monotonic() + WAIT_S
            replies: list[bytes] = []
            while len(replies) < 50:
                assert time.monotonic() < deadline, (echoed, len(replies))
                r, _, _ = select.select([server, client], [], [], 0.05)
                for s in r:
                    data, addr = s.recvfrom(100)
                    if s is server:
                        assert addr == proxy.forward_address
                        s.sendto(b"pong" + data[4:], addr)  # reply to the last sender
                        echoed += 1
                    else:
                        replies.append(data)
            assert sorted(replies) == sorted(b"pong%d" % k for k in range(50))
        finally:
            proxy.stop()
        # The proxy's thread counts a datagram after its sendto, so the client can hold the
        # 50th reply before the count does: read the counter once the thread has joined.
        assert proxy.stats["down"].forwarded == 50
    server.close()
    client.close()


def test_cli_listens_forwards_and_prints_counters() -> None:
    rx = _udp()
    tx = _udp()
    p = subprocess.Popen(
        [sys.executable, str(TOOL), "--listen", "127.0.0.1:0", "--to",
         "{}:{}".format(*rx.getsockname()), "--loss", "0", "--jitter-ms", "1", "--seed", "3",
         "--duration", "30"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        assert p.stdout is not None
        first = p.stdout.readline()
        assert "listening on udp:127.0.0.1:" in first, first
        port = int(first.split("udp:127.0.0.1:")[1].split()[0])
        got: dict[int, float] = {}
        deadline = time.monotonic() + WAIT_S
        for k in range(20):
            tx.sendto(STAMP.pack(k, time.monotonic()), ("127.0.0.1", port))
        while len(got) < 20:
            assert time.monotonic() < deadline
            _drain(rx, got, 0.05)
        p.terminate()
        out, _ = p.communicate(timeout=WAIT_S)
        summary = json.loads(out.strip().splitlines()[-1])
        assert summary["up"]["received"] == 20 and summary["up"]["forwarded"] == 20
        assert p.returncode == 0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        rx.close()
        tx.close()


def test_bad_settings_refused() -> None:
    with pytest.raises(ValueError, match="loss"):
        lp.LossyProxy(("127.0.0.1", 0), ("127.0.0.1", 9), loss=1.5)
    r = subprocess.run(
        [sys.executable, str(TOOL), "--listen", "127.0.0.1:0", "--to", "127.0.0.1:9",
         "--duration", "0"],
        capture_output=True, text=True, timeout=WAIT_S,
    )  # fmt: skip
    assert r.returncode == 2 and "--duration" in r.stderr


def test_link_dropped_counter_sees_the_proxy_losses() -> None:
    """Two Links through the proxy (no jitter, so no reordering): the receiver's sequence-gap
    count `dropped` equals the datagrams the proxy dropped, except drops after the last one
    that arrived (a gap shows only when a later frame comes)."""
    n = 600
    with Link("udpin:127.0.0.1:0") as rx:
        with lp.LossyProxy(
            ("127.0.0.1", 0), rx.local_address, loss=0.15, seed=11, record=True
        ) as proxy:
            proxy.start(duration_s=60)
            with Link(f"udpout:127.0.0.1:{proxy.listen_address[1]}") as tx:
                up = proxy.stats["up"]
                got = 0
                deadline = time.monotonic() + WAIT_S
                for k in range(n):
                    tx.send(tx.mav.heartbeat_encode(2, 12, 1, 0, 4))
                    if (k + 1) % 25 == 0:
                        while up.received < k + 1:
                            assert time.monotonic() < deadline
                            got += len(rx.poll(0.002))
                while got < n - up.dropped:
                    assert time.monotonic() < deadline
                    got += len(rx.poll(0.01))
            proxy.stop()
        sched = up.scheduled_s
        trailing = len(sched) - 1 - max(k for k, s in enumerate(sched) if s is not None)
        assert rx.counters.received == n - up.dropped
        assert rx.counters.dropped == up.dropped - trailing
        assert up.dropped > 0

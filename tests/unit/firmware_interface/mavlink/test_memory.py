"""In-memory transports (firmware_interface/mavlink/memory.py): chunks in order, a read of an
empty end steps the peer's program first, a closed peer reads as a socket's end of stream, and
a Link over a pipe carries the bytes a socket would."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as mav

from firmware_interface.mavlink import Link, LinkConfigError
from firmware_interface.mavlink.memory import MemorySocket, MemoryTransport, Pipe


def test_chunks_arrive_in_order_and_an_empty_read_steps_the_peer_first() -> None:
    p = Pipe("t")
    a, b = MemorySocket(p.a), MemorySocket(p.b)
    turns: list[int] = []

    def peer_turn() -> None:  # the program at b answers when a waits for it
        turns.append(1)
        b.send(b"answer")

    p.a.on_empty = peer_turn
    a.sendall(b"one")
    a.sendall(b"two")
    assert b.recv(64) == b"one" and b.recv(64) == b"two"
    with pytest.raises(BlockingIOError):
        b.recv(64)  # b has no hook: nothing to read is nothing to read
    assert a.recv(64) == b"answer" and turns == [1]
    assert a.readable() and turns == [1, 1]  # a's inbox was empty again: the peer had a turn


def test_a_closed_peer_ends_a_stream_and_drops_what_is_sent_to_it() -> None:
    p = Pipe("t")
    a, b = MemorySocket(p.a), MemorySocket(p.b)
    a.sendall(b"last")
    a.close()
    assert b.recv(64) == b"last"
    assert b.recv(64) == b""  # end of stream, as a socket's recv after the peer's close
    b.sendall(b"to nobody")
    assert not p.a.inbox
    with pytest.raises(BlockingIOError):
        b.recvfrom(64)  # datagrams: nothing queued, whatever the peer's state


def test_a_discarding_end_counts_but_keeps_nothing() -> None:
    p = Pipe("gcs")
    p.b.discard = True
    MemorySocket(p.a).sendall(b"x" * 100)
    assert p.a.bytes_written == 100 and not p.b.inbox


def test_a_link_over_a_pipe_carries_what_a_socket_link_would() -> None:
    p = Pipe("offboard")
    tx = Link("mem:tx:0", source_system=1, source_component=1, transport=MemoryTransport(p.a))
    rx = Link("mem:rx:0", source_system=1, source_component=191, transport=MemoryTransport(p.b))
    hb = mav.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)
    ping = mav.MAVLink_ping_message(123, 7, 0, 0)
    tx.send_many([hb, ping])
    got = rx.poll(0.0)
    assert [m.get_type() for m in got] == ["HEARTBEAT", "PING"]
    assert got[1].time_usec == 123 and got[1].get_srcComponent() == 1
    assert rx.counters.bytes_in == tx.counters.bytes_out == p.a.bytes_written
    assert rx.counters.datagrams_dropped == 0


def test_an_in_memory_link_needs_its_transport() -> None:
    with pytest.raises(LinkConfigError, match="in-memory"):
        Link("mem:x:0")

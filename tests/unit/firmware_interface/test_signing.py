"""Signing configuration: key files, the 2015-epoch timestamp clock (PROTOCOLS.md section 5)."""

from __future__ import annotations

import itertools
import time
from pathlib import Path

import pytest

from firmware_interface.signing import (
    DEFAULT_ACCEPT_UNSIGNED,
    EPOCH_2015_UNIX_S,
    SigningClock,
    SigningConfig,
    SigningError,
    load_key,
)

KEY = bytes(range(32))


def test_epoch_constant_is_2015_01_01_utc() -> None:
    import datetime as dt

    assert int(dt.datetime(2015, 1, 1, tzinfo=dt.UTC).timestamp()) == EPOCH_2015_UNIX_S


def test_load_raw_and_hex_keys(tmp_path: Path) -> None:
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    assert load_key(raw) == KEY
    hexed = tmp_path / "hex.key"
    hexed.write_text(KEY.hex().upper() + "\n")  # hex with a trailing newline, any case
    assert load_key(hexed) == KEY


@pytest.mark.parametrize(
    ("content", "why"),
    [
        (b"short", "32 raw bytes or 64 hex"),
        (b"z" * 64, "not hexadecimal"),
        (bytes(32), "all-zero key disables"),
        (bytes(33), "got 33 bytes"),
    ],
)
def test_bad_key_files(tmp_path: Path, content: bytes, why: str) -> None:
    p = tmp_path / "bad.key"
    p.write_bytes(content)
    with pytest.raises(SigningError, match=why):
        load_key(p)


def test_missing_key_file(tmp_path: Path) -> None:
    with pytest.raises(SigningError, match="cannot read"):
        load_key(tmp_path / "nope.key")


def test_config_checks() -> None:
    cfg = SigningConfig(KEY)
    assert cfg.accept_unsigned == DEFAULT_ACCEPT_UNSIGNED == ("HEARTBEAT", "RADIO_STATUS")
    assert cfg.sign_outgoing and cfg.link_id == 0
    with pytest.raises(SigningError, match="32 bytes"):
        SigningConfig(b"x" * 31)
    with pytest.raises(SigningError, match="link_id"):
        SigningConfig(KEY, link_id=256)


def test_from_file(tmp_path: Path) -> None:
    p = tmp_path / "k"
    p.write_bytes(KEY)
    cfg = SigningConfig.from_file(p, link_id=4)
    assert cfg.key == KEY and cfg.link_id == 4


def test_clock_tracks_real_time_since_2015_and_never_goes_back() -> None:
    def ticks(unix_ns: int) -> int:  # 10 us ticks since the 2015 epoch
        return (unix_ns - EPOCH_2015_UNIX_S * 1_000_000_000) // 10_000

    before = time.time_ns()
    clock = SigningClock()
    t0 = clock.now()
    after = time.time_ns()
    # between the real-time reads around it, however long they took (+1 tick: the rounding of
    # the clock's two parts)
    assert ticks(before) <= t0 <= ticks(after) + 1
    samples = [clock.now() for _ in range(1000)]
    assert all(b >= a for a, b in itertools.pairwise(samples))
    assert samples[-1] >= t0

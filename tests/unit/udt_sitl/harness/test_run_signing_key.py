"""The run's signing key (README "Run"): the launcher makes it as a ground station would."""

from __future__ import annotations

import hashlib
import stat
from pathlib import Path

from firmware_interface.scenario import load_case
from firmware_interface.signing import load_key
from udt_sitl.harness import launcher


def test_the_run_key_is_the_sha256_of_a_passphrase_a_ground_station_can_be_given(
    tmp_path: Path,
) -> None:
    # MAVProxy's `signing key PASSPHRASE` (and QGroundControl) sign with SHA-256(passphrase):
    # the passphrase file is what a user gives a ground station to join the signed link
    st = launcher.Stack(load_case(3), tmp_path)
    assert st.signing_key is not None and st.signing_passphrase is not None
    phrase = st.signing_passphrase.read_text().strip()
    assert load_key(st.signing_key) == hashlib.sha256(phrase.encode()).digest()
    for p in (st.signing_key, st.signing_passphrase):
        assert stat.S_IMODE(p.stat().st_mode) == 0o600
    assert str(st.signing_passphrase) in st.gcs_description()

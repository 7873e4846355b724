"""Preparing real SITL firmware (udt_sitl.harness.sitl): the start-up facts of shared/firmware/README.md
and PX4's px4-rc.mavlink / ArduPilot's -I port rules, checked without running a firmware."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest

from udt_sitl.harness.sitl import (
    ArduPilotSitl,
    Px4Sitl,
    SitlError,
    claim_instance,
    px4_rc_params,
    sitl_binary,
)
from udt_sitl.harness.sitl import _free as sitl_free


def _fake_px4(tmp_path: Path) -> Path:
    bin_ = tmp_path / "build" / "bin"
    bin_.mkdir(parents=True)
    (tmp_path / "build" / "etc").mkdir()
    px4 = bin_ / "px4"
    px4.write_text("#!/bin/sh\n")
    px4.chmod(0o555)
    (bin_ / "px4-alias.sh").write_text(
        "#!/bin/sh\nalias param='px4-param --instance $px4_instance'\n"
        "alias set='px4-set'\nalias commander='px4-commander --instance $px4_instance'\n"
    )
    return px4


def test_px4_rc_params_is_a_param_set_per_value() -> None:
    text = px4_rc_params({"THR_MDL_FAC": 1.0, "MPC_XY_VEL_MAX": 3.3, "COM_RC_IN_MODE": 4})
    lines = [ln for ln in text.splitlines() if not ln.startswith("#")]
    assert lines == [
        "param set THR_MDL_FAC 1",
        "param set MPC_XY_VEL_MAX 3.3",
        "param set COM_RC_IN_MODE 4",
    ]


def test_px4_work_folder_has_the_alias_links_and_params_first_on_path(tmp_path: Path) -> None:
    binary = _fake_px4(tmp_path)
    sitl = Px4Sitl(binary, tmp_path / "run" / "px4", instance=3, speed=4.0)
    (tmp_path / "run" / "px4").mkdir(parents=True)
    (tmp_path / "run" / "px4" / "parameters.bson").write_text("stale")
    sitl.prepare()
    assert not (sitl.work / "parameters.bson").exists()  # a fresh parameter store every run
    b = sitl.bindir
    assert (b / "px4").resolve() == binary.resolve()
    # every alias but `set` (a shell builtin there) runs through a px4-NAME link to px4
    assert (b / "px4-param").is_symlink() and (b / "px4-commander").is_symlink()
    assert not (b / "px4-set").exists()
    assert "param set THR_MDL_FAC 1" in (b / "px4-rc.params").read_text()
    env = sitl.env({"PATH": "/usr/bin"})
    assert env["PATH"].split(":")[0] == str(b)  # found before the build's own bin and etc
    assert env["PX4_SIM_SPEED_FACTOR"] == "4"
    assert env["PX4_SYS_AUTOSTART"] == "10016"
    argv = sitl.argv()
    assert argv[argv.index("-i") + 1] == "3"
    # px4-rc.simulator / px4-rc.mavlink: 4560 + N, onboard 14580 + N -> 14540 + N
    assert (sitl.sim_port, sitl.offboard_port, sitl.gcs_local_port) == (4563, 14543, 18573)


def test_ardupilot_instance_moves_its_ports_by_ten(tmp_path: Path) -> None:
    sitl = ArduPilotSitl(
        _fake_px4(tmp_path), tmp_path / "ap", (47.0, 8.0, 488.0, 0.0), 2, {"GUID_OPTIONS": 8}
    )
    sitl.prepare()
    assert (sitl.json_port, sitl.mavlink_port, sitl.gcs_port) == (9022, 5780, 5782)
    assert "-I2" in sitl.argv()
    assert sitl.defaults_file.read_text() == "GUID_OPTIONS 8\n"


def test_sitl_binary_is_absolute_and_named_when_missing(tmp_path: Path) -> None:
    binary = _fake_px4(tmp_path)
    assert sitl_binary("X_BIN", {"X_BIN": str(binary)}).is_absolute()
    with pytest.raises(SitlError, match="X_BIN is not set"):
        sitl_binary("X_BIN", {})
    with pytest.raises(SitlError, match="not an executable"):
        sitl_binary("X_BIN", {"X_BIN": str(tmp_path / "nothing")})


def test_claim_skips_a_busy_port_and_a_held_instance() -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        taken = busy.getsockname()[1]
        free = []
        for _ in range(3):
            with socket.socket() as s:
                s.bind(("127.0.0.1", 0))
                free.append(s.getsockname()[1])
        tcp = socket.SOCK_STREAM
        table = {0: [(taken, tcp)], 1: [(free[0], tcp)], 2: [(free[1], tcp)]}
        first = claim_instance("test-claim", table)
        try:
            assert first.instance == 1  # instance 0's port is in use
            second = claim_instance("test-claim", table)  # 1 is locked by the first claim
            assert second.instance == 2
            second.release()
        finally:
            first.release()
        again = claim_instance("test-claim", table)
        assert again.instance == 1
        again.release()


def test_a_tcp_port_in_time_wait_is_free_a_listening_one_is_not() -> None:
    # The firmware's and the plant's TCP listeners set SO_REUSEADDR, so a port whose last
    # connection lingers in TIME_WAIT (the server side closed first, as when a run's SITL is
    # stopped) can be listened on again at once; a port with a listener cannot.
    tcp = socket.SOCK_STREAM
    lsock = socket.socket()
    lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    lsock.bind(("127.0.0.1", 0))
    lsock.listen(1)
    port = lsock.getsockname()[1]
    client = socket.create_connection(("127.0.0.1", port))
    server_side, _ = lsock.accept()
    assert not sitl_free(port, tcp)  # listening
    server_side.close()  # the server closes first: its end of the connection is in TIME_WAIT
    client.close()
    lsock.close()
    assert sitl_free(port, tcp)
    table = {0: [(port, tcp)]}
    claim = claim_instance("test-time-wait", table)
    assert claim.instance == 0
    claim.release()

"""A real ground station on a live run (issue 16 item 2): MAVProxy, from its PyPI package.

MAVProxy runs as its own process (``--daemon --non-interactive``) on the GCS link of each
autopilot: udt-autopilot's ``--gcs udpout`` port (signed: MAVProxy joins with the run's
passphrase, ``signing key``), real PX4's own GCS link to udp 14550, and ArduPilot's SERIAL1
(tcp, signed once the companion has handed ArduPilot the key). Each time it must see the
vehicle, fetch the whole parameter table (MAVProxy tries MAVLink FTP first and falls back to
PARAM_REQUEST_LIST) with the values the launcher set, and announce the offboard mode.
"""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from firmware_interface.autopilot import params as prm
from firmware_interface.scenario import load_case
from udt_sitl.harness import sitl
from udt_sitl.harness.launcher import Stack, apply_overrides, free_port, run

MAVPROXY = Path(sys.executable).with_name("mavproxy.py")
pytestmark = pytest.mark.skipif(not MAVPROXY.exists(), reason="MAVProxy not installed (dev extra)")


class MavProxy:
    """MAVProxy on ``master``, its console in ``out/mavproxy.log``, its parameters in
    ``out/mav.parm`` once it has them all. With ``fetch`` it is told ``param fetch`` on its
    console once it has found the vehicle, as a user does on PX4: PX4 broadcasts a few
    PARAM_VALUEs of its own at start, after which MAVProxy only fills the gaps, ten a second."""

    def __init__(
        self, master: str, out: Path, passphrase: str | None = None, fetch: bool = False
    ) -> None:
        out.mkdir(parents=True, exist_ok=True)
        self.out = out
        argv = [str(MAVPROXY), f"--master={master}", "--daemon", "--source-system", "255"]
        argv += ["--state-basedir", str(out)]
        if not fetch:
            argv.append("--non-interactive")
        if passphrase:
            argv += ["--cmd", f"signing key {passphrase}"]
        self.log = out / "mavproxy.log"
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            argv,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.PIPE if fetch else subprocess.DEVNULL,
            env=env,
            text=True,
        )
        self._reader = threading.Thread(target=self._read, args=(fetch,), daemon=True)
        self._reader.start()

    def _read(self, fetch: bool) -> None:
        assert self.proc.stdout is not None
        with self.log.open("w") as fh:
            for line in self.proc.stdout:
                fh.write(line)
                fh.flush()
                if fetch and "Detected vehicle 1:1" in line and self.proc.stdin is not None:
                    self.proc.stdin.write("param fetch\n")
                    self.proc.stdin.flush()
                    fetch = False

    def stop(self) -> str:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._reader.join(timeout=10)
        return self.log.read_text(errors="replace")

    def params(self) -> dict[str, float]:
        """The parameter file MAVProxy writes when it has received every parameter."""
        found = list(self.out.rglob("mav.parm"))
        assert found, f"MAVProxy wrote no mav.parm under {self.out}"
        out: dict[str, float] = {}
        for line in found[0].read_text().splitlines():
            parts = line.split()
            if len(parts) >= 2 and not line.startswith("#"):
                out[parts[0]] = float(parts[1])
        return out


def _check_console(text: str, mode: str) -> int:
    """The facts a user reads on MAVProxy's console; the number of parameters it received."""
    assert re.search(r"Detected vehicle 1:1 on link", text), text[-3000:]
    got = re.search(r"Received (\d+) parameters", text)
    assert got, text[-3000:]
    assert f"Mode {mode}" in text, text[-3000:]
    return int(got.group(1))


@pytest.mark.integration
def test_mavproxy_on_udt_autopilots_gcs_link(tmp_path: Path) -> None:
    port = free_port(socket.SOCK_DGRAM)
    out = tmp_path / "run"
    gcs: list[MavProxy] = []
    lines: list[str] = []

    def during(st: Stack) -> None:
        if not gcs:  # the run's passphrase exists once the stack is up
            assert st.signing_passphrase is not None
            phrase = st.signing_passphrase.read_text().strip()
            gcs.append(MavProxy(f"udpin:127.0.0.1:{port}", tmp_path / "mavproxy", phrase))

    try:
        # paced (2x real time): a ground station needs wall time to find the vehicle and
        # download the parameters, and in full lockstep the mission is over in ~6 s of it
        res = run(
            load_case(3),
            out,
            realtime=True,
            speed=2.0,
            record=False,
            gcs=f"udpout:127.0.0.1:{port}",
            during=during,
            progress=lines.append,
        )
    finally:
        text = gcs[0].stop() if gcs else ""
    assert res.summary["mission_ok"], res.summary.get("why_not_ok")
    assert any(f"udpout:127.0.0.1:{port}" in ln for ln in lines), lines
    n = _check_console(text, "OFFBOARD")
    assert n == len(prm.PARAM_TABLE)
    # the values are the autopilot's own (signed link: an unsigned request would be refused)
    got = gcs[0].params()
    own = prm.AutopilotParams.from_scenario(load_case(3))
    for name in prm.param_names():
        assert got[name] == pytest.approx(prm.get_param(own, name), rel=1e-5)


@pytest.mark.system
@pytest.mark.skipif(not os.environ.get("PX4_SITL_BIN"), reason="PX4_SITL_BIN not set")
def test_mavproxy_on_real_px4s_gcs_link(tmp_path: Path) -> None:
    # PX4 SITL's GCS link sends to udp 14550, where MAVProxy and QGroundControl listen
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.bind(("127.0.0.1", 14550))
        except OSError:
            pytest.skip("udp 14550 is taken by another ground station")
    gcs = MavProxy("udpin:127.0.0.1:14550", tmp_path / "mavproxy", fetch=True)
    s = apply_overrides(load_case(3), duration_s=150.0)  # PX4's boot and EKF2 alignment too
    try:
        # paced at real time, as a user watching on a ground station runs it: in full lockstep
        # PX4 flies the mission in ~7 s of wall time, before MAVProxy's parameter download ends
        res = run(s, tmp_path / "px4run", autopilot="px4", realtime=True, record=False,
                  wall_timeout_s=600.0)  # fmt: skip
    finally:
        text = gcs.stop()
    assert res.summary["mission_ok"], res.summary.get("why_not_ok")
    n = _check_console(text, "OFFBOARD")
    assert n > 500  # PX4's whole table, not a few
    got = gcs.params()
    for name, value in sitl.px4_sitl_params(s.vehicle, s.sensors.position_source).items():
        assert got[name] == pytest.approx(value, rel=1e-5), name


@pytest.mark.system
@pytest.mark.skipif(not os.environ.get("ARDUPILOT_SITL_BIN"), reason="ARDUPILOT_SITL_BIN not set")
def test_mavproxy_on_real_ardupilots_second_serial_port(tmp_path: Path) -> None:
    # SERIAL1 (tcp 5762 + 10 N) is ArduPilot SITL's GCS port; signed once the companion has
    # handed over the run's key, so MAVProxy joins with the passphrase
    gcs: list[MavProxy] = []

    def during(st: Stack) -> None:
        if not gcs and st.sitl is not None and st.phase in ("STREAM", "OFFBOARD", "ARM"):
            assert st.signing_passphrase is not None
            phrase = st.signing_passphrase.read_text().strip()
            master = f"tcp:127.0.0.1:{st.sitl.gcs_port}"
            gcs.append(MavProxy(master, tmp_path / "mavproxy", phrase))

    s = apply_overrides(load_case(3), duration_s=150.0)
    try:
        res = run(s, tmp_path / "aprun", autopilot="ardupilot", realtime=True, speed=4.0,
                  record=False, wall_timeout_s=600.0, during=during)  # fmt: skip
    finally:
        text = gcs[0].stop() if gcs else ""
    assert res.summary["mission_ok"], res.summary.get("why_not_ok")
    n = _check_console(text, "GUIDED_NOGPS")  # attitude and thrust setpoints, no position
    assert n > 500
    got = gcs[0].params()
    for name, value in sitl.ardupilot_sitl_params(
        s.arm.ardupilot_servo, s.sensors.position_source
    ).items():
        assert got[name] == pytest.approx(value, rel=1e-5), name

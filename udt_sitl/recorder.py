"""The Rerun recorder: the tap files of all three programs -> one recording on ``sim_time``.

The recorder is a sink (ARCHITECTURE.md): no plant, autopilot or control code imports Rerun.
Each program writes its records with ``firmware_interface.tap``; the launcher feeds the new lines
of every file to a ``Recorder`` while the run goes on (so a viewer opened with ``--spawn`` sees
the run live and a killed program leaves what it wrote) and closes it at the end.

Layout of the recording:
- every numeric record path is an entity with a scalar series (vectors as ``path/x|y|z`` or
  ``path/0..n``), every text record a ``TextLog``;
- ``world/...`` is the 3-D scene: the surface plate, the body (``world/body``, its pose from
  ``plant/truth``), its rotors, the arm (``world/body/arm`` turned by the true joint angle), the
  contact point, and arrows for the true, estimated and desired contact force at the tool tip;
- the blueprint opens on the scene beside force, thrust and angle plots and the phase log.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from firmware_interface.frames import quat_to_rot
from firmware_interface.scenario import Scenario

FORCE_ARROW_M_PER_N = 0.1  # arrow length per newton in the 3-D view
TIMELINE = "sim_time"

#: (entity, label) of the plots the blueprint shows
FORCE_SERIES = (
    "/companion/force_des_n",
    "/companion/force_est_n",
    "/companion/force_est_hybrid_n",
    "/plant/truth/force_e/z",
)
THRUST_SERIES = ("/companion/thrust_sp_n", "/plant/truth/thrust_n")
ANGLE_SERIES = (
    "/plant/truth/roll_deg",
    "/companion/roll_sp_deg",
    "/plant/truth/joint_deg",
    "/companion/alpha_sp_deg",
)


class Recorder:
    """Buffers records and sends them to a Rerun recording in column batches."""

    def __init__(
        self,
        out: str | Path,
        scenario: Scenario,
        *,
        spawn: bool = False,
        application_id: str = "udt-sitl",
        recording_id: str | None = None,
    ) -> None:
        import rerun as rr

        self.rr = rr
        self.scenario = scenario
        self.rec = rr.RecordingStream(application_id, recording_id=recording_id)
        self.out = Path(out)
        self._sinks(spawn)
        self._num: dict[str, tuple[list[int], list[Any]]] = defaultdict(lambda: ([], []))
        self._text: list[dict[str, Any]] = []
        self._last_pose: tuple[int, list[float], list[float]] | None = None
        self._last_contact_w: list[float] | None = None
        self.records = 0
        self._static_scene()
        self._blueprint()

    def _sinks(self, spawn: bool) -> None:
        rr = self.rr
        if spawn:
            # A viewer of its own plus the file: the run shows live and is kept.
            self.rec.spawn(connect=False)
            self.rec.set_sinks(rr.FileSink(str(self.out)), rr.GrpcSink())
        else:
            self.rec.save(str(self.out))

    # ---- static content --------------------------------------------------------------------

    def _static_scene(self) -> None:
        rr, s = self.rr, self.scenario
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        surf = s.surface
        half = [surf.size_m / 2, surf.size_m / 2, surf.thickness_m / 2]
        n = np.array(surf.normal_w)
        centre = np.array(surf.point_w) + n * surf.thickness_m / 2
        # The plate is the (X, Y) plane turned by beta about +X (paper Sec. II-A).
        b = surf.beta_rad
        q_xyzw = [math.sin(b / 2), 0.0, 0.0, math.cos(b / 2)]
        self.rec.log(
            "world/surface",
            rr.Boxes3D(
                centers=[centre],
                half_sizes=[half],
                quaternions=[rr.Quaternion(xyzw=q_xyzw)],
                colors=[[120, 160, 200, 90]],
                fill_mode="solid",
            ),
            static=True,
        )
        if s.world.ground:
            self.rec.log(
                "world/ground",
                rr.Boxes3D(
                    centers=[[0, 0, -0.005]], half_sizes=[[3, 3, 0.005]], colors=[[90, 90, 90, 60]]
                ),
                static=True,
            )
        v = s.vehicle
        pts, colors = [], []
        for bearing, ccw in zip(v.rotor_yaw_deg_frd, v.rotor_ccw, strict=True):
            # FRD bearing -> FLU position: y flips sign.
            a = math.radians(bearing)
            pts.append(
                [v.rotor_arm_m * math.cos(a), -v.rotor_arm_m * math.sin(a), v.rotor_height_m]
            )
            colors.append([40, 200, 40] if ccw else [220, 60, 60])
        self.rec.log(
            "world/body/rotors",
            rr.Points3D(
                pts, radii=v.rotor_radius_m, colors=colors, labels=["M1", "M2", "M3", "M4"]
            ),
            static=True,
        )
        self.rec.log(
            "world/body/frame",
            rr.Boxes3D(half_sizes=[[x / 2 for x in v.body_size_m]], colors=[[230, 230, 230]]),
            static=True,
        )
        self.rec.log(
            "world/body/arms",
            rr.LineStrips3D([[[0, 0, 0], p] for p in pts], colors=[[200, 200, 200]]),
            static=True,
        )
        arm = s.arm
        self.rec.log(
            "world/body/arm/link",
            rr.LineStrips3D(
                [[[0, 0, 0], [0, 0, arm.length_m]]],
                radii=arm.link_radius_m,
                colors=[[250, 200, 60]],
            ),
            static=True,
        )
        self.rec.log(
            "world/body/arm/tip",
            rr.Points3D([[0, 0, arm.length_m]], radii=arm.tip_radius_m, colors=[[250, 120, 0]]),
            static=True,
        )

    def _blueprint(self) -> None:
        import rerun.blueprint as rrb

        bp = rrb.Blueprint(
            rrb.Horizontal(
                rrb.Spatial3DView(name="scene", origin="/world"),
                rrb.Vertical(
                    rrb.TimeSeriesView(
                        name="contact force along Z_E (N)", contents=list(FORCE_SERIES)
                    ),
                    rrb.TimeSeriesView(name="total thrust (N)", contents=list(THRUST_SERIES)),
                    rrb.TimeSeriesView(
                        name="roll and joint angle (deg)", contents=list(ANGLE_SERIES)
                    ),
                    rrb.TimeSeriesView(
                        name="position: truth and the autopilot's estimate (m, W)",
                        contents=["/plant/truth/pos_w/**", "/companion/ap/pos_w/**"],
                    ),
                    rrb.TextLogView(
                        name="mission phase, autopilot mode and messages",
                        contents=["/companion/phase", "/autopilot/mode", "/companion/statustext"],
                    ),
                ),
                column_shares=[3, 2],
            ),
            collapse_panels=True,
        )
        self.rec.send_blueprint(bp)

    # ---- records ---------------------------------------------------------------------------

    def add(self, records: Iterable[dict[str, Any]]) -> None:
        for r in records:
            self.records += 1
            p = r.get("p")
            if not isinstance(p, str):
                continue
            if "s" in r:
                self._text.append(r)
                continue
            v = r.get("v")
            t = r.get("t")
            if not isinstance(t, int) or v is None:
                continue
            ts, vs = self._num[p]
            ts.append(t)
            vs.append(v)
            if p.endswith("_rad"):  # degrees read better on the plots
                ts2, vs2 = self._num[p[: -len("_rad")] + "_deg"]
                ts2.append(t)
                vs2.append([math.degrees(x) for x in v] if isinstance(v, list) else math.degrees(v))

    def flush(self) -> None:
        rr = self.rr
        self._scene_columns()
        for path, (ts, vs) in self._num.items():
            if not ts:
                continue
            times = rr.TimeColumn(TIMELINE, duration=_us(ts))
            first = vs[0]
            if isinstance(first, list):
                width = len(first)
                arr = np.array(
                    [
                        x if isinstance(x, list) and len(x) == width else [np.nan] * width
                        for x in vs
                    ],
                    dtype=np.float64,
                )
                names = ("x", "y", "z") if width == 3 else tuple(str(i) for i in range(width))
                for i, name in enumerate(names):
                    self.rec.send_columns(
                        f"{path}/{name}",
                        indexes=[times],
                        columns=rr.Scalars.columns(scalars=arr[:, i]),
                    )
            else:
                arr1 = np.array(
                    [float(x) if isinstance(x, int | float) else np.nan for x in vs],
                    dtype=np.float64,
                )
                self.rec.send_columns(
                    path, indexes=[times], columns=rr.Scalars.columns(scalars=arr1)
                )
            ts.clear()
            vs.clear()
        for r in self._text:
            self.rec.set_time(TIMELINE, duration=np.timedelta64(int(r["t"]), "us"))
            why = r.get("why")
            text = r["s"] if not why else f"{r['s']}: {why}"
            level = (
                rr.TextLogLevel.WARN
                if "ABORT" in r["s"] or "FAILSAFE" in str(why or "").upper()
                else rr.TextLogLevel.INFO
            )
            self.rec.log(r["p"], rr.TextLog(text, level=level))
        self._text.clear()

    def _scene_columns(self) -> None:
        """Body pose, arm angle, contact point and force arrows from the buffered records."""
        rr = self.rr
        pos = self._num.get("plant/truth/pos_w")
        quat = self._num.get("plant/truth/quat_w_b")
        if pos and quat and pos[0] and quat[0]:
            n = min(len(pos[0]), len(quat[0]))
            t = _us(pos[0][:n])
            q = np.asarray(quat[1][:n], dtype=np.float64)
            self.rec.send_columns(
                "world/body",
                indexes=[rr.TimeColumn(TIMELINE, duration=t)],
                columns=rr.Transform3D.columns(
                    translation=np.asarray(pos[1][:n], dtype=np.float64),
                    quaternion=q[:, [1, 2, 3, 0]],  # (w, x, y, z) -> Rerun's (x, y, z, w)
                ),
            )
            self._last_pose = (pos[0][n - 1], pos[1][n - 1], quat[1][n - 1])
        joint = self._num.get("plant/truth/joint_rad")
        if joint and joint[0]:
            t = _us(joint[0])
            a = np.asarray(joint[1], dtype=np.float64)
            quats = np.stack([np.sin(a / 2), 0 * a, 0 * a, np.cos(a / 2)], axis=1)
            off = np.tile([0.0, 0.0, self.scenario.arm.joint_offset_m], (len(a), 1))
            self.rec.send_columns(
                "world/body/arm",
                indexes=[rr.TimeColumn(TIMELINE, duration=t)],
                columns=rr.Transform3D.columns(translation=off, quaternion=quats),
            )
        cp = self._num.get("plant/truth/contact_point_w")
        cnt = self._num.get("plant/truth/contact")
        fw = self._num.get("plant/truth/force_w")
        if cp and cp[0]:
            t = _us(cp[0])
            self.rec.send_columns(
                "world/contact",
                indexes=[rr.TimeColumn(TIMELINE, duration=t)],
                columns=rr.Points3D.columns(
                    positions=np.asarray(cp[1], dtype=np.float64)
                ).partition([1] * len(cp[0])),
            )
            self._last_contact_w = cp[1][-1]
        if fw and fw[0] and cp and cp[0]:
            n = min(len(fw[0]), len(cp[1]))
            t = _us(fw[0][:n])
            origins = np.asarray(cp[1][:n], dtype=np.float64)
            vecs = np.asarray(fw[1][:n], dtype=np.float64) * FORCE_ARROW_M_PER_N
            self.rec.send_columns(
                "world/force/true",
                indexes=[rr.TimeColumn(TIMELINE, duration=t)],
                columns=rr.Arrows3D.columns(origins=origins, vectors=vecs).partition([1] * n),
            )
        est = self._num.get("companion/force_est_w")
        if est and est[0] and self._last_contact_w is not None:
            n = len(est[0])
            t = _us(est[0])
            origins = np.tile(self._last_contact_w, (n, 1))
            vecs = np.asarray(est[1], dtype=np.float64) * FORCE_ARROW_M_PER_N
            self.rec.send_columns(
                "world/force/estimated",
                indexes=[rr.TimeColumn(TIMELINE, duration=t)],
                columns=rr.Arrows3D.columns(
                    origins=origins, vectors=vecs, colors=np.tile([80, 160, 255], (n, 1))
                ).partition([1] * n),
            )
        des = self._num.get("companion/force_des_n")
        if des and des[0] and self._last_contact_w is not None:
            nrm = np.array(self.scenario.surface.normal_w)
            n = len(des[0])
            t = _us(des[0])
            mags = np.asarray([float(x) for x in des[1]], dtype=np.float64)
            self.rec.send_columns(
                "world/force/desired",
                indexes=[rr.TimeColumn(TIMELINE, duration=t)],
                columns=rr.Arrows3D.columns(
                    origins=np.tile(self._last_contact_w, (n, 1)),
                    vectors=np.outer(mags, nrm) * FORCE_ARROW_M_PER_N,
                    colors=np.tile([120, 255, 120], (n, 1)),
                ).partition([1] * n),
            )
        del cnt  # the contact count is plotted as its own series

    def close(self) -> None:
        self.flush()
        self.rec.flush()
        self.rec.disconnect()


def _us(t_us: list[int]) -> np.ndarray:
    """Sim time stamps as exact durations (float seconds would round 0.1 s to 99999999 ns)."""
    return np.asarray(t_us, dtype=np.int64).astype("timedelta64[us]")


def body_tip_w(
    pos_w: list[float], quat_w_b: list[float], joint_rad: float, scenario: Scenario
) -> np.ndarray:
    """The tool tip in W from the body pose and the joint angle (for plots and checks)."""
    R = quat_to_rot(quat_w_b)
    arm = scenario.arm
    ca, sa = math.cos(joint_rad), math.sin(joint_rad)
    link_b = np.array([0.0, -sa, ca]) * arm.length_m  # R_x(alpha) e3
    return np.asarray(pos_w) + R @ (np.array([0.0, 0.0, arm.joint_offset_m]) + link_b)

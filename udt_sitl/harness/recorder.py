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

FORCE_ARROW_M_PER_N = 0.25  # arrow length per newton in the 3-D view (said in its legend)
FORCE_ARROW_RADIUS_M = 0.012
#: the true, estimated and desired arrows coincide in HOLD: each is drawn this far (m) from the
#: contact point along the surface, across the view, so the three stand side by side
ARROW_OFFSET_M = {"true": 0.0, "estimated": 0.04, "desired": -0.04}
TIMELINE = "sim_time"
#: the vehicle's trail in the 3-D view: the last TRAIL_S of its path, a point every TRAIL_DT_US,
#: logged once per TRAIL_EVERY_US (so its size grows with the run's length, not its square)
TRAIL_S = 30.0
TRAIL_DT_US = 100_000
TRAIL_EVERY_US = 1_000_000
#: where the mission's phases go as state changes (a StateTimelineView under the plots)
PHASE_ENTITY = "/mission/phase"

# Colours (RGB) and names the blueprint gives the series and the arrows: one hue per quantity
# (true: red, estimated: blue, desired: green), the second estimate and setpoints lighter.
TRUE_RGB = (220, 50, 50)
EST_RGB = (40, 120, 230)
EST2_RGB = (150, 110, 220)
DES_RGB = (30, 170, 70)
TRAIL_RGB = (240, 200, 40)
ARROW_RGB = {"true": TRUE_RGB, "estimated": EST_RGB, "desired": DES_RGB}

#: entity -> (label, colour, width) of the plots the blueprint shows
SERIES_STYLE: dict[str, tuple[str, tuple[int, int, int], float]] = {
    "/plant/truth/force_e/z": ("true (plant)", TRUE_RGB, 2.0),
    "/companion/force_est_n": ("Kalman estimate", EST_RGB, 1.5),
    "/companion/force_est_hybrid_n": ("hybrid estimate", EST2_RGB, 1.0),
    "/companion/force_des_n": ("desired", DES_RGB, 2.5),
    "/plant/truth/thrust_n": ("rotor thrust (plant)", TRUE_RGB, 1.5),
    "/companion/thrust_sp_n": ("thrust setpoint (companion)", DES_RGB, 3.0),
    "/plant/truth/roll_deg": ("roll (plant)", TRUE_RGB, 1.5),
    "/companion/roll_sp_deg": ("roll setpoint", DES_RGB, 2.5),
    "/plant/truth/joint_deg": ("joint alpha (plant)", (230, 140, 30), 1.5),
    "/companion/alpha_sp_deg": ("joint setpoint", (20, 150, 150), 2.5),
    # position: one hue per axis, the truth strong and the autopilot's estimate light
    "/plant/truth/pos_w/x": ("x (plant)", (220, 50, 50), 2.0),
    "/plant/truth/pos_w/y": ("y (plant)", (30, 170, 70), 2.0),
    "/plant/truth/pos_w/z": ("z (plant)", (40, 120, 230), 2.0),
    "/companion/ap/pos_w/x": ("x (autopilot)", (250, 160, 160), 1.0),
    "/companion/ap/pos_w/y": ("y (autopilot)", (150, 225, 160), 1.0),
    "/companion/ap/pos_w/z": ("z (autopilot)", (150, 190, 250), 1.0),
}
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
LEGEND = """Force arrows ending at the tool tip, {scale:g} m per newton: **red** the true contact force
(plant, in the middle), **blue** the Kalman estimate (companion), **green** the desired force
f_E^d = {f_des:.3f} N, side by side. Yellow line: the vehicle's path (last {trail:g} s); yellow
dot: the contact point while the tip touches. Plots share sim_time; the strip marks the phases."""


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
        from udt_sitl.harness.summary import desired_pose

        self.f_des = float(desired_pose(scenario).force_n)
        # in the plate, across the plate's tilt axis X: the direction a side view sees
        across = np.cross(np.array(scenario.surface.normal_w), [1.0, 0.0, 0.0])
        across /= np.linalg.norm(across)
        self._offset = {k: d * across for k, d in ARROW_OFFSET_M.items()}
        self._trail: list[tuple[int, list[float]]] = []  # (t, position) every TRAIL_DT_US
        self._trail_logged_us = -(1 << 62)
        self._static_scene()
        self._styles()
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
                colors=[[120, 160, 200, 60]],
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
            colors.append([170, 170, 170] if ccw else [110, 110, 110])
        self.rec.log(
            "world/body/rotors",
            rr.Points3D(
                pts,
                radii=v.rotor_radius_m,
                colors=colors,
                labels=["M1", "M2", "M3", "M4"],
                show_labels=False,  # four labels on a 0.25 m frame overlap; hover shows them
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

    def _styles(self) -> None:
        """Labels, colours and widths of the plotted series, and the legend text."""
        rr = self.rr
        for path, (label, rgb, width) in SERIES_STYLE.items():
            self.rec.log(path, rr.SeriesLines(names=label, colors=[rgb], widths=width), static=True)
        self.rec.log(
            "legend",
            rr.TextDocument(
                LEGEND.format(scale=FORCE_ARROW_M_PER_N, f_des=self.f_des, trail=TRAIL_S),
                media_type=rr.MediaType.MARKDOWN,
            ),
            static=True,
        )

    def _camera(self) -> tuple[list[float], list[float]]:
        """(eye, target): looking at the midpoint of take-off and the planned contact, from the
        side, far enough to hold both with the vehicle's 0.5 m arm in view."""
        s = self.scenario
        contact = np.array(s.surface.point_w, dtype=float)
        start = np.array([0.0, 0.0, s.mission.takeoff_alt_m])
        target = 0.7 * contact + 0.3 * start
        span = max(1.0, float(np.linalg.norm(contact - start)))
        eye = target + np.array([2.4 * span, -0.9 * span, 0.5 * span])
        return eye.tolist(), target.tolist()

    def _blueprint(self) -> None:
        import rerun.blueprint as rrb

        f = self.f_des
        eye, target = self._camera()
        linked = rrb.TimeAxis(link=rrb.components.LinkAxis.LinkToGlobal)

        def plot(name: str, contents: list[str], y: tuple[float, float] | None = None) -> Any:
            return rrb.TimeSeriesView(
                name=name,
                contents=contents,
                axis_x=linked,
                axis_y=rrb.ScalarAxis(range=y, zoom_lock=False) if y is not None else None,
                plot_legend=rrb.PlotLegend(rrb.components.Corner2D.LeftTop),
            )

        bp = rrb.Blueprint(
            rrb.Horizontal(
                rrb.Vertical(
                    rrb.Spatial3DView(
                        name="scene (world frame, Z up)",
                        origin="/world",
                        eye_controls=rrb.EyeControls3D(position=eye, look_target=target),
                    ),
                    rrb.TextDocumentView(name="legend", origin="/legend"),
                    row_shares=[6, 1],
                ),
                rrb.Vertical(
                    rrb.StateTimelineView(name="mission phase", origin=PHASE_ENTITY),
                    # the plateau in view: spikes of the estimate at contact would set the range
                    plot("contact force along Z_E (N)", list(FORCE_SERIES), (-0.3 * f, 1.6 * f)),
                    plot("total thrust (N)", list(THRUST_SERIES)),
                    plot("roll and joint angle (deg)", list(ANGLE_SERIES)),
                    plot(
                        "position: truth and the autopilot's estimate (m, W)",
                        ["/plant/truth/pos_w/**", "/companion/ap/pos_w/**"],
                    ),
                    rrb.TextLogView(
                        name="mission phase, autopilot mode and messages",
                        contents=["/companion/phase", "/autopilot/mode", "/companion/statustext"],
                    ),
                    row_shares=[1, 3, 2, 2, 2, 2],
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
            if r["p"] == "companion/phase":
                self.rec.log(PHASE_ENTITY, rr.StateChange(state=r["s"]))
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
            self._add_trail(pos[0][:n], pos[1][:n])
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
            # a point only while the tip touches (the count of contact points per record)
            touching = (
                [int(c) > 0 for c in cnt[1][: len(cp[0])]]
                if cnt and len(cnt[1]) >= len(cp[0])
                else [True] * len(cp[0])
            )
            self.rec.send_columns(
                "world/contact",
                indexes=[rr.TimeColumn(TIMELINE, duration=t)],
                columns=rr.Points3D.columns(
                    positions=np.asarray(
                        [p for p, on in zip(cp[1], touching, strict=True) if on], dtype=np.float64
                    ).reshape(-1, 3),
                    radii=np.full(sum(touching), 0.02),
                    colors=np.tile(TRAIL_RGB, (sum(touching), 1)),
                ).partition([1 if on else 0 for on in touching]),
            )
            self._last_contact_w = cp[1][-1]
        if fw and fw[0] and cp and cp[0]:
            n = min(len(fw[0]), len(cp[1]))
            vecs = np.asarray(fw[1][:n], dtype=np.float64)
            self._arrows("true", fw[0][:n], np.asarray(cp[1][:n], dtype=np.float64), vecs)
        # the companion's estimate and setpoint are along the surface normal Z_E (its force
        # loop's input and goal), drawn at the last contact point
        nrm = np.array(self.scenario.surface.normal_w)
        for key, path in (
            ("estimated", "companion/force_est_n"),
            ("desired", "companion/force_des_n"),
        ):
            col = self._num.get(path)
            if col and col[0] and self._last_contact_w is not None:
                mags = np.asarray([float(x) for x in col[1]], dtype=np.float64)
                tips = np.tile(self._last_contact_w, (len(mags), 1))
                self._arrows(key, col[0], tips, np.outer(mags, nrm))

    def _arrows(self, key: str, ts: list[Any], tips: np.ndarray, force_n: np.ndarray) -> None:
        """Force arrows of one kind (ARROW_RGB[key]) at sim times ``ts``, each ending at its
        tip (the push comes from the tool side, in front of the plate), set off along the
        plate by ARROW_OFFSET_M[key]."""
        rr = self.rr
        n = len(force_n)
        vecs = force_n * FORCE_ARROW_M_PER_N
        self.rec.send_columns(
            f"world/force/{key}",
            indexes=[rr.TimeColumn(TIMELINE, duration=_us(ts))],
            columns=rr.Arrows3D.columns(
                origins=tips - vecs + self._offset[key],
                vectors=vecs,
                colors=np.tile(ARROW_RGB[key], (n, 1)),
                radii=np.full(n, FORCE_ARROW_RADIUS_M),
            ).partition([1] * n),
        )

    def _add_trail(self, ts: list[int], ps: list[Any]) -> None:
        """The vehicle's path: a point every TRAIL_DT_US; the last TRAIL_S of it logged as one
        line strip once every TRAIL_EVERY_US of sim time."""
        rr = self.rr
        tr = self._trail
        for t, p in zip(ts, ps, strict=False):
            if not tr or t - tr[-1][0] >= TRAIL_DT_US:
                tr.append((t, p))
            if t - self._trail_logged_us >= TRAIL_EVERY_US and len(tr) >= 2:
                self._trail_logged_us = t
                keep = [q for tq, q in tr if t - tq <= TRAIL_S * 1e6]
                del tr[: len(tr) - len(keep)]
                self.rec.set_time(TIMELINE, duration=np.timedelta64(int(t), "us"))
                self.rec.log(
                    "world/trail",
                    rr.LineStrips3D([keep], radii=0.006, colors=[TRAIL_RGB]),
                )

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

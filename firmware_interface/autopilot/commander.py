"""Arming, flight modes, offboard keep-alive, failsafes and the land detector (PROTOCOLS.md s. 2).

PX4's behaviour as the offboard API sees it:

- modes are PX4's (main, sub) pairs, published as ``custom_mode = (main << 16) | (sub << 24)``;
- the offboard signal is there while the last accepted setpoint (SET_ATTITUDE_TARGET /
  SET_POSITION_TARGET_LOCAL_NED) is younger than ``COM_OF_LOSS_T`` (sim time), PX4's
  ``commander/HealthAndArmingChecks/checks/offboardCheck.cpp``: no count and no rate, so one
  setpoint just before DO_SET_MODE is enough (MAVSDK's set, arm, ``offboard.start()``); never a
  setpoint is no signal;
- armed, OFFBOARD is entered only with the signal; disarmed, any mode change is taken
  (``UserModeIntention.cpp``: "Always allow mode change while disarmed") and arming in OFFBOARD
  then needs the signal (``modeCheck.cpp``: "No offboard signal" is an arming check failure);
- losing the signal in OFFBOARD, armed, triggers the failsafe
  (``COM_OBL_RC_ACT``: 0 / 5 position hold -> AUTO.LOITER, 4 land -> AUTO.LAND);
- arming needs healthy sensors, a converged estimator and a landed vehicle (or the force code
  21196); a vehicle landed for ``COM_DISARM_LAND`` disarms itself, one armed but never flown
  after ``COM_DISARM_PRFLT``.

Everything here runs on sim time (integer microseconds from HIL_SENSOR).
"""

from __future__ import annotations

from dataclasses import dataclass

from firmware_interface.autopilot.params import OBL_ACT_LAND, AutopilotParams

__all__ = ["MODES", "Commander", "Mode", "custom_mode", "mode_from_custom"]


@dataclass(frozen=True)
class Mode:
    name: str
    main: int
    sub: int = 0

    @property
    def custom_mode(self) -> int:
        return custom_mode(self.main, self.sub)


def custom_mode(main: int, sub: int) -> int:
    """PX4's HEARTBEAT.custom_mode (PROTOCOLS.md section 2)."""
    return (main << 16) | (sub << 24)


MANUAL = Mode("MANUAL", 1)
ALTCTL = Mode("ALTCTL", 2)
POSCTL = Mode("POSCTL", 3)
TAKEOFF = Mode("AUTO.TAKEOFF", 4, 2)
LOITER = Mode("AUTO.LOITER", 4, 3)
LAND = Mode("AUTO.LAND", 4, 6)
ACRO = Mode("ACRO", 5)
OFFBOARD = Mode("OFFBOARD", 6)
STABILIZED = Mode("STABILIZED", 7)
MODES: tuple[Mode, ...] = (
    MANUAL,
    ALTCTL,
    POSCTL,
    TAKEOFF,
    LOITER,
    LAND,
    ACRO,
    OFFBOARD,
    STABILIZED,
)
# Without RC sticks the manual modes cannot fly; ALTCTL / POSCTL hold position like PX4 with
# centred sticks.
_HOLD_LIKE = frozenset(("AUTO.LOITER", "POSCTL", "ALTCTL"))
_NEED_RC = frozenset(("MANUAL", "ACRO", "STABILIZED"))

# EXTENDED_SYS_STATE.landed_state (MAV_LANDED_STATE)
LANDED_ON_GROUND = 1
LANDED_IN_AIR = 2
LANDED_TAKEOFF = 3
LANDED_LANDING = 4

# Land detector thresholds (PX4 LNDMC_* style): near the home height, not moving.
_LAND_ALT_M = 0.25
_LAND_VZ_M_S = 0.3
_LAND_VXY_M_S = 0.5
_LAND_TIME_US = 500_000
_AIRBORNE_ALT_M = 0.35


def mode_from_custom(main: int, sub: int) -> Mode | None:
    for m in MODES:
        if m.main == main and (m.sub == sub or (m.main != 4 and sub == 0)):
            return m
    return None


class Commander:
    def __init__(self, params: AutopilotParams) -> None:
        self.p = params
        self.armed = False
        self.mode = LOITER
        self.landed = True
        self.ever_airborne = False
        self.armed_at_us = 0
        self.landed_since_us = 0
        self._land_candidate_us: int | None = None
        self.last_setpoint_us: int | None = None
        self.failsafe = False
        self.failsafe_reason = ""
        self.mode_changed_us = 0
        self.events: list[str] = []  # STATUSTEXT lines for the offboard link, drained by it
        self.t_us = 0

    # ---- commands ------------------------------------------------------------------------

    def on_setpoint(self, t_us: int) -> None:
        self.last_setpoint_us = t_us

    def offboard_signal(self, t_us: int) -> bool:
        """PX4's ``!offboard_control_signal_lost`` (offboardCheck.cpp): ``now < timestamp +
        COM_OF_LOSS_T`` for the last setpoint, False when none ever came. PX4 also asks for a
        valid local position / velocity when the setpoint controls them; here the estimate is
        valid from convergence on, which arming already requires, and stays valid."""
        last = self.last_setpoint_us
        return last is not None and t_us - last < self.p.offboard_loss_timeout_s * 1e6

    def arm(self, t_us: int, checks_ok: bool, reason: str, force: bool) -> tuple[bool, str]:
        if self.armed:
            return True, "already armed"
        if not force:
            if not checks_ok:
                return False, f"Arming denied: {reason}"
            if not self.landed:
                return False, "Arming denied: not landed"
            if self.mode.name in _NEED_RC:
                return False, f"Arming denied: {self.mode.name} needs RC"
            if self.mode is OFFBOARD and not self.offboard_signal(t_us):
                return False, "Arming denied: no offboard signal"
        self.armed = True
        self.armed_at_us = t_us
        self.ever_airborne = not self.landed
        self.failsafe = False
        self.events.append("Armed by external command")
        return True, "armed"

    def disarm(self, t_us: int, force: bool, why: str = "external command") -> tuple[bool, str]:
        if not self.armed:
            return True, "already disarmed"
        if not force and not self.landed:
            return False, "Disarming denied: not landed"
        self.armed = False
        self.events.append(f"Disarmed by {why}")
        return True, "disarmed"

    def set_mode(self, mode: Mode, t_us: int) -> tuple[bool, str]:
        if mode is self.mode:
            return True, "mode unchanged"
        if mode.name in _NEED_RC:
            return False, f"{mode.name} needs RC"
        if mode is OFFBOARD and self.armed and not self.offboard_signal(t_us):
            return False, "Switching to OFFBOARD denied: no offboard signal"
        self._enter(mode, t_us)
        return True, mode.name

    def _enter(self, mode: Mode, t_us: int) -> None:
        self.mode = mode
        self.mode_changed_us = t_us
        if mode is OFFBOARD:
            self.failsafe = False

    # ---- periodic --------------------------------------------------------------------------

    def update(
        self,
        t_us: int,
        alt_above_home_m: float,
        vel_ned: list[float],
        thrust_u: float,
        hover_u: float,
    ) -> None:
        self.t_us = t_us
        p = self.p
        # Offboard keep-alive on sim time: the same signal as the entry rule (PX4 uses one flag).
        if self.mode is OFFBOARD and self.armed and not self.offboard_signal(t_us):
            act = LAND if p.offboard_loss_action == OBL_ACT_LAND else LOITER
            self._enter(act, t_us)
            self.failsafe = True
            self.failsafe_reason = "offboard setpoints lost"
            self.events.append(f"Failsafe: offboard lost, switching to {act.name}")
        self._land_detector(t_us, alt_above_home_m, vel_ned, thrust_u, hover_u)
        if self.armed and self.landed:
            limit = (
                p.auto_disarm_s
                if self.ever_airborne
                else max(p.preflight_disarm_s, p.auto_disarm_s)
            )
            since = max(self.landed_since_us, self.armed_at_us)
            if limit > 0.0 and t_us - since >= limit * 1e6:
                self.disarm(t_us, True, "auto disarm (landed)")
                if self.mode is LAND:
                    self._enter(LOITER, t_us)

    def _land_detector(
        self, t_us: int, alt: float, vel: list[float], thrust_u: float, hover_u: float
    ) -> None:
        if not self.armed:
            self.landed = alt < _AIRBORNE_ALT_M or self.landed
            if self.landed:
                self._land_candidate_us = None
            return
        if self.landed:
            if alt > _AIRBORNE_ALT_M or vel[2] < -0.8:
                self.landed = False
                self.ever_airborne = True
                self._land_candidate_us = None
            return
        still = (
            alt < _LAND_ALT_M
            and abs(vel[2]) < _LAND_VZ_M_S
            and vel[0] * vel[0] + vel[1] * vel[1] < _LAND_VXY_M_S * _LAND_VXY_M_S
            # Ground contact carries part of the weight: the controller then asks for less
            # than hover thrust (PX4's land detector uses the same cue).
            and thrust_u < 0.9 * hover_u
        )
        if not still:
            self._land_candidate_us = None
            return
        if self._land_candidate_us is None:
            self._land_candidate_us = t_us
        elif t_us - self._land_candidate_us >= _LAND_TIME_US:
            self.landed = True
            self.landed_since_us = t_us
            self.events.append("Landing detected")

    # ---- views -----------------------------------------------------------------------------

    @property
    def hold_like(self) -> bool:
        return self.mode.name in _HOLD_LIKE

    def landed_state(self) -> int:
        if self.landed:
            return LANDED_ON_GROUND
        if self.mode is LAND:
            return LANDED_LANDING
        if self.mode is TAKEOFF:
            return LANDED_TAKEOFF
        return LANDED_IN_AIR

"""The approach's contact switch ignores the start-of-approach transient (issue 6 closed loop).

When the approach segment starts, the vehicle tilts into the acceleration and the Kalman
estimate shows a transient of up to ~0.4 N for 40-80 ms (measured in the closed loop, cases 1
and 2). Contact cannot happen before the tip has covered half the standoff at the approach
speed, so the switch only counts estimates from then on; a real touch later still switches.
"""

from __future__ import annotations

from firmware_interface.scenario import load_case
from tests.helpers.toy_mission import FRICTIONLESS, ToyWorld, fly
from udt_sitl.companion.mission import Mission, Phase, Telemetry


def test_a_transient_at_the_start_of_the_approach_is_not_the_touch() -> None:
    s = load_case(3).override({**FRICTIONLESS})
    seen: list[int] = []

    def transient(world: ToyWorld, tel: Telemetry, mission: Mission) -> None:
        if mission.phase is Phase.APPROACH:
            if not seen:
                seen.append(tel.t_us)
            if tel.t_us - seen[0] < 120_000:  # six 50 Hz estimates at 0.4 N (threshold 0.15)
                tel.force_n = 0.4

    mission, _world, log, _ = fly(s, hook=transient)
    assert seen
    t_contact = next(t for t, p, _ in log if p is Phase.CONTACT)
    # the touch is where the toy surface is: half the standoff / speed (1 s) at least
    gate_us = 0.5e6 * s.mission.approach_standoff_m / s.mission.approach_speed_m_s
    assert t_contact - seen[0] >= gate_us
    assert mission.phase is Phase.DONE, mission.abort_reason


def test_the_same_transient_after_the_gate_does_switch() -> None:
    # The gate is a time from the approach's start, not a filter: three estimates over the
    # threshold once it has passed switch to CONTACT at once (CONTACT_SAMPLES).
    s = load_case(3).override({**FRICTIONLESS})
    gate_us = 0.5e6 * s.mission.approach_standoff_m / s.mission.approach_speed_m_s
    seen: list[int] = []

    def late(world: ToyWorld, tel: Telemetry, mission: Mission) -> None:
        if mission.phase is Phase.APPROACH:
            if not seen:
                seen.append(tel.t_us)
            if tel.t_us - seen[0] >= gate_us:
                tel.force_n = 0.4

    _, _, log, _ = fly(s, hook=late)
    t_contact = next(t for t, p, _ in log if p is Phase.CONTACT)
    # the third estimate at or after the gate (50 Hz control): within 3 periods of it
    assert gate_us <= t_contact - seen[0] <= gate_us + 3 * 20_000

"""The paper's Table I recomputed from the six case scenarios by the static-equilibrium model
(``udt-sitl model --table``, ``make demo``)."""

from __future__ import annotations

import math
from typing import Any

from firmware_interface.scenario import load_case
from udt_sitl.companion import model

TABLE_KEYS = ("case", "beta_deg", "roll_deg", "alpha_deg", "force_n", "thrust_n")


def table_rows() -> list[dict[str, Any]]:
    """Table I of the paper recomputed from the six case scenarios."""
    rows = []
    for n in range(1, 7):
        s = load_case(n)
        roll = s.mission.roll_deg
        assert roll is not None  # the six cases are specified by roll
        pose = model.pose_for_roll(
            math.radians(s.surface.beta_deg),
            math.radians(roll),
            s.mass_total_kg * s.world.gravity_m_s2,
            s.vehicle.thrust_max_n,
        )
        d = pose.as_dict_deg()
        rows.append(
            {
                "case": n,
                "beta_deg": round(d["beta_deg"], 9),
                "roll_deg": round(d["roll_deg"], 9),
                "alpha_deg": round(d["alpha_deg"], 9),
                "force_n": d["force_n"],
                "thrust_n": d["thrust_n"],
            }
        )
    return rows


def print_table(rows: list[dict[str, Any]]) -> None:
    print(
        f"{'case':>4} {'beta (deg)':>10} {'phi_d (deg)':>11} {'alpha_d (deg)':>13} {'f_E^d (N)':>10} {'T_sum^d (N)':>11}"
    )
    for r in rows:
        print(
            f"{r['case']:>4} {r['beta_deg']:>10.0f} {r['roll_deg']:>11.0f} {r['alpha_deg']:>13.0f} "
            f"{r['force_n']:>10.4f} {r['thrust_n']:>11.4f}"
        )

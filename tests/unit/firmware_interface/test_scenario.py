"""Scenario loading: types, ranges, named cases and the error messages (ARCHITECTURE.md)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from firmware_interface import scenario as sc


def test_six_cases_share_one_vehicle_of_076_kg() -> None:
    masses = set()
    for n in sc.case_numbers():
        s = sc.load_case(n)
        assert s.case == n
        masses.add(round(s.mass_total_kg, 12))
        assert s.vehicle == sc.VehicleConfig()
    assert masses == {0.76}


@pytest.mark.parametrize(("n", "beta", "roll"), [(1, -30, -5), (3, -60, -10), (6, -90, -20)])
def test_case_values(n: int, beta: float, roll: float) -> None:
    s = sc.load_case(n)
    assert (s.surface.beta_deg, s.mission.roll_deg) == (beta, roll)


def test_scenarios_are_frozen() -> None:
    s = sc.load_case(1)
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.surface.beta_deg = 10.0  # type: ignore[misc]


def test_bad_case_number() -> None:
    with pytest.raises(sc.ScenarioError, match=r"case = 7 .*\[1, 6\]"):
        sc.load_case(7)


@pytest.mark.parametrize(
    ("doc", "words"),
    [
        (
            "[surface]\nbeta_deg = 95.0\n",
            r"surface.beta_deg = 95.0 is invalid: valid range is \[-90.0, 90.0\] deg",
        ),
        ("[surface]\nfriction = -0.1\n", r"surface.friction = -0.1 .*\[0.0, 2.0\]"),
        (
            "[vehicle]\nmass_body_kg = 'heavy'\n",
            r"vehicle.mass_body_kg = 'heavy' .*expected a number",
        ),
        ("[vehicle]\ninertia_kgm2 = [0.1, 0.1]\n", r"vehicle.inertia_kgm2 .*list of 3 values"),
        ("[vehicle]\nwings = 2\n", r"vehicle.wings .*unknown key"),
        ("[run]\nseed = 1.5\n", r"run.seed = 1.5 .*integer"),
        (
            "[companion.observer]\nkind = 'magic'\n",
            r"companion.observer.kind .*one of kalman, hybrid",
        ),
        (
            "[physics]\nrate_hz = 1100.0\n",
            r"physics.rate_hz .*whole multiple of sensors.imu_rate_hz",
        ),
        ("[mission]\nroll_deg = -10.0\nforce_n = 2.0\n", r"not both"),
        ("[sensors]\nnoise = 1\n", r"sensors.noise = 1 .*true or false"),
        ("base = 'case9'\n", r"no such named scenario"),
    ],
)
def test_bad_values_are_named_with_their_range(tmp_path: Path, doc: str, words: str) -> None:
    f = tmp_path / "s.toml"
    f.write_text(doc)
    with pytest.raises(sc.ScenarioError, match=words):
        sc.load_scenario(f)


def test_file_with_base_and_overrides(tmp_path: Path) -> None:
    f = tmp_path / "s.toml"
    f.write_text("base = 'case4'\n[surface]\nfriction = 0.0\n[run]\nseed = 7\n")
    s = sc.load_scenario(f)
    assert (
        s.case == 4 and s.surface.beta_deg == -60 and s.surface.friction == 0.0 and s.run.seed == 7
    )


def test_override_dotted_keys_revalidates() -> None:
    s = sc.load_case(3).override({"surface.beta_deg": 45.0, "mission.roll_deg": 10.0})
    assert s.surface.beta_deg == 45.0
    with pytest.raises(sc.ScenarioError, match=r"surface\.beta_deg"):
        s.override({"surface.beta_deg": -91.0})


def test_round_trip_through_dict() -> None:
    s = sc.load_case(5)
    assert sc.scenario_from_dict(sc.to_dict(s)) == s


def test_surface_normal_and_default_point() -> None:
    s = sc.load_case(5).surface  # beta = -90: a wall, normal +Y (west) in NWU
    n = s.normal_w
    assert n == pytest.approx((0.0, 1.0, 0.0), abs=1e-12)
    p = s.point_w
    assert p == pytest.approx((0.0, s.distance_m, s.origin_point_m[2]), abs=1e-12)


def test_every_parameter_documents_unit_and_range() -> None:
    rows = sc.schema_rows()
    assert len(rows) > 100
    for key, _default, _unit, rng, desc in rows:
        assert desc, f"{key} has no description"
        if key != "name":  # a free text
            assert rng, f"{key} has no range"

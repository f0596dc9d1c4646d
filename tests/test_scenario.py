"""Scenario files: by name and by path, every shipped one loads, errors name file/key/value."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from service.mpc import Cylinder, MPCConfig, Prism
from service.reference import GaussianReference, WaypointReference
from service.scenario import Scenario, ScenarioError, load_scenario, scenario_names
from service.simulation import PlantConfig

SHIPPED = ("case1", "case2", "crossing", "forest", "swap", "swarm64", "swarm128")

MINIMAL = """
description = "a test scenario"
duration_s = 5.0
[formation]
shape = "polygon"
count = 3
radius = 1.5
[reference]
kind = "waypoints"
waypoints = [[0, 0, -5], [10, 0, -5]]
speed = 1.0
"""


def _write(tmp_path: Path, text: str, name: str = "mine.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_shipped_scenarios_are_listed() -> None:
    assert set(SHIPPED) <= set(scenario_names())


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_scenario_loads(name: str) -> None:
    s = load_scenario(name)
    assert isinstance(s, Scenario) and s.name == name and s.description
    assert isinstance(s.mpc, MPCConfig) and isinstance(s.plant, PlantConfig)
    assert s.initial_states.shape == (s.n_drones, 6) == (s.formation.offsets.shape[0], 6)
    assert np.all(np.isfinite(s.initial_states))
    assert np.all(s.initial_states[:, 2] < 0), "NED: flying altitude means z < 0"
    assert 0 < s.duration_s <= 60
    # Nobody starts inside an obstacle or too close to another drone.
    r = s.mpc.avoidance_params.r_drone
    for o in s.obstacles:
        centre = o.center if isinstance(o, Cylinder) else np.mean(o.vertices, axis=0)
        assert np.min(np.linalg.norm(s.initial_states[:, :2] - centre, axis=1)) > 1.0
    d = np.linalg.norm(s.initial_states[:, None, :3] - s.initial_states[None, :, :3], axis=-1)
    assert np.min(d + np.eye(s.n_drones) * 1e9) > 2 * r


def test_paper_cases_have_the_paper_setup() -> None:
    c1, c2 = load_scenario("case1"), load_scenario("case2")
    assert isinstance(c1.reference, GaussianReference) and c1.mpc.formation == "consensus"
    assert isinstance(c2.reference, WaypointReference) and c2.mpc.formation == "virtual"
    for s in (c1, c2):
        assert s.n_drones == 4
        angles = np.degrees(np.arctan2(s.formation.offsets[:, 1], s.formation.offsets[:, 0]))
        np.testing.assert_allclose(np.sort(angles % 360), [45, 135, 225, 315], atol=1e-9)
        assert any(isinstance(o, Cylinder) for o in s.obstacles)
        assert any(np.any(np.asarray(o.velocity) != 0) for o in s.obstacles), "a moving obstacle"
    assert any(isinstance(o, Prism) for o in c1.obstacles + c2.obstacles)
    # Case 2: horizontal, then a vertical climb (NED: z decreases).
    wp = c2.reference.waypoints
    assert wp[1, 2] == wp[0, 2] and wp[1, 0] > wp[0, 0] and wp[2, 2] < wp[1, 2]


def test_forest_is_seeded_and_swap_goals_are_antipodal() -> None:
    a, b = load_scenario("forest"), load_scenario("forest")
    assert a.n_drones == 16 and len(a.obstacles) >= 10
    assert [o.center for o in a.obstacles] == [o.center for o in b.obstacles]
    other = load_scenario("forest", seed=99)
    assert [o.center for o in other.obstacles] != [o.center for o in a.obstacles]
    swap = load_scenario("swap")
    goals = swap.reference.sample(np.array([0.0]))[0] + swap.formation.offsets
    np.testing.assert_allclose(goals[:, :2], -swap.initial_states[:, :2] , atol=0.35)


def test_load_by_path(tmp_path: Path) -> None:
    s = load_scenario(_write(tmp_path, MINIMAL))
    assert s.name == "mine" and s.n_drones == 3 and s.obstacles == ()
    assert s.mpc == MPCConfig()  # defaults where the file is silent
    same = load_scenario(str(tmp_path / "mine.toml"))
    np.testing.assert_array_equal(same.initial_states, s.initial_states)


def test_overrides() -> None:
    s = load_scenario("case2", avoidance="explicit", formation="consensus", horizon=30,
                      control_horizon=15, duration_s=10.0)
    assert (s.mpc.avoidance, s.mpc.formation, s.mpc.horizon, s.mpc.control_horizon) == (
        "explicit", "consensus", 30, 15)
    assert s.duration_s == 10.0
    base = load_scenario("case2")
    assert base.mpc.limits == s.mpc.limits  # untouched parts stay
    replaced = dataclasses.replace(base, mpc=dataclasses.replace(base.mpc, avoidance="log-barrier"))
    assert replaced.mpc.avoidance == "log-barrier"
    assert load_scenario("case2", avoidance=None).mpc.avoidance == base.mpc.avoidance


@pytest.mark.parametrize(
    ("edit", "key", "value"),
    [
        (("speed = 1.0", "speed = 1.0\nsped = 2.0"), "reference.sped", 2.0),
        (("speed = 1.0", 'speed = "fast"'), "reference.speed", "fast"),
        (("count = 3", "count = 2.5"), "formation.count", 2.5),
        (('kind = "waypoints"', 'kind = "spline"'), "reference.kind", "spline"),
        (("duration_s = 5.0", "duration_s = -1.0"), "duration_s", -1.0),
        (("[formation]", "[mpc]\nhorizon = 0\n[formation]"), "mpc.horizon", 0),
        (("[formation]", "[mpc.limits]\na_max = -2.0\n[formation]"), "mpc.limits.a_max", -2.0),
        (("[formation]", "[mpc]\ncontrol_horizon = 30\n[formation]"), "mpc", None),
        (("[formation]", "[mpc.limits]\np_min = [0, 0, 0]\np_max = [0, 1, 1]\n[formation]"),
         "mpc.limits", None),
        (("radius = 1.5", "radius = 1.5\nedges = [[0, 7]]"), "formation.edges", [[0, 7]]),
        (("[reference]", "[[obstacles]]\nkind = 'cylinder'\ncenter = [1, 2]\nradius = 1e9\n"
                        "[reference]"), "obstacles[0].radius", 1e9),
        (("[formation]", "[mpc.weights]\nq_poz = 1.0\n[formation]"), "mpc.weights.q_poz", 1.0),
        (("[formation]", "colour = 'red'\n[formation]"), "colour", "red"),
    ],
)
def test_errors_name_file_key_and_value(tmp_path: Path, edit: tuple, key: str, value: object
                                        ) -> None:
    path = _write(tmp_path, MINIMAL.replace(*edit, 1))
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    err = info.value
    assert err.source == str(path) and err.key == key
    assert str(path) in str(err)
    if err.reason == "unknown key":  # named as written, with the table it is in
        table, _, name = key.rpartition(".")
        assert repr(name) in str(err) and (f"[{table}]" if table else "top level") in str(err)
        assert err.value == value
    else:
        assert key in str(err)
        if value is not None:
            assert err.value == value and repr(value) in str(err)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (("waypoints =", "waypionts ="),
         "unknown key 'waypionts' in [reference] (did you mean 'waypoints'?)"),
        (("duration_s", "duratoin_s"), "unknown key 'duratoin_s' at the top level "
                                       "(did you mean 'duration_s'?)"),
        (("[formation]", "[mpc]\nhorizn = 12\n[formation]"),
         "unknown key 'horizn' in [mpc] (did you mean 'horizon'?)"),
        (("[formation]", "[mpc.weights]\nq_poz = 1.0\n[formation]"),
         "unknown key 'q_poz' in [mpc.weights] (did you mean 'q_pos'?)"),
        (("count = 3", "count = 3\nzzz = 1"), "unknown key 'zzz' in [formation] (known: "),
    ],
)
def test_misspelled_key_is_named_with_the_likely_intended_one(
    tmp_path: Path, edit: tuple, message: str
) -> None:
    path = _write(tmp_path, MINIMAL.replace(*edit, 1))
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert str(info.value).startswith(f"{path}: ")
    assert message in str(info.value)
    assert "missing required key" not in str(info.value)


def test_toml_syntax_error_names_file_line_and_column(tmp_path: Path) -> None:
    path = _write(tmp_path, MINIMAL.replace("count = 3", "count = ", 1))
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    text = str(info.value)
    line = MINIMAL.splitlines().index("count = 3") + 1
    assert text.startswith(f"{path}, line {line}, column ") and "invalid TOML" in text
    assert "None" not in text and "<toml>" not in text


def test_obstacle_errors(tmp_path: Path) -> None:
    bad_prism = MINIMAL + """
[[obstacles]]
kind = "prism"
vertices = [[0, 0], [1, 1], [2, 2]]
"""
    with pytest.raises(ScenarioError, match=r"obstacles\[0\]"):
        load_scenario(_write(tmp_path, bad_prism))
    bad_kind = MINIMAL + '\n[[obstacles]]\nkind = "sphere"\n'
    with pytest.raises(ScenarioError, match="sphere"):
        load_scenario(_write(tmp_path, bad_kind))


def test_unknown_name_lists_the_known_ones() -> None:
    with pytest.raises(ScenarioError, match="unknown scenario") as info:
        load_scenario("case9")
    assert "case1" in str(info.value) and info.value.key == "name"


def test_unknown_override_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="colour"):
        load_scenario("case1", colour="red")
    with pytest.raises(ScenarioError, match="avoidance"):
        load_scenario("case1", avoidance="teleport")
    with pytest.raises(ScenarioError, match=r"nothere\.toml"):
        load_scenario(tmp_path / "nothere.toml")


def test_per_method_tuning(tmp_path: Path) -> None:
    text = MINIMAL + """
[mpc]
horizon = 15
[mpc.avoidance_params]
margin = 0.3
penalty_weight = 40.0
[mpc.tuning.penalty-linear]
max_iter = 60
[mpc.tuning.penalty-linear.avoidance_params]
penalty_weight = 12.0
"""
    path = _write(tmp_path, text)
    tuned = load_scenario(path, avoidance="penalty-linear").mpc
    assert (tuned.max_iter, tuned.horizon) == (60, 15)
    assert tuned.avoidance_params.penalty_weight == 12.0
    assert tuned.avoidance_params.margin == 0.3  # the common value stays
    plain = load_scenario(path, avoidance="explicit").mpc
    assert plain.max_iter == MPCConfig().max_iter and plain.avoidance_params.penalty_weight == 40.0
    assert plain.nlp_hessian == "method"
    exact = _write(tmp_path, MINIMAL + "[mpc.tuning.log-barrier]\nnlp_hessian = \"exact\"\n",
                   "exact.toml")
    assert load_scenario(exact, avoidance="log-barrier").mpc.nlp_hessian == "exact"
    assert load_scenario(exact, avoidance="log-barrier",
                         nlp_hessian="limited-memory").mpc.nlp_hessian == "limited-memory"
    wrong = _write(tmp_path, MINIMAL + "[mpc]\nnlp_hessian = \"newton\"\n", "wrong.toml")
    with pytest.raises(ScenarioError, match="nlp_hessian"):
        load_scenario(wrong)
    bad = _write(tmp_path, MINIMAL + "[mpc.tuning.magic]\nmax_iter = 3\n", "bad.toml")
    with pytest.raises(ScenarioError, match="magic") as info:
        load_scenario(bad)
    assert info.value.key == "mpc.tuning.magic"
    typo = _write(tmp_path, MINIMAL + "[mpc.tuning.explicit.weights]\nq_poss = 3.0\n", "t.toml")
    with pytest.raises(ScenarioError) as info:
        load_scenario(typo, avoidance="explicit")
    assert info.value.key == "mpc.tuning.explicit.weights.q_poss"


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (("[formation]", "[mpc]\nhorizon = -3\n[formation]"), "mpc.horizon = -3: must be >= 1"),
        (("[formation]", "[mpc.avoidance_params]\nr_drone = 20.0\n[formation]"),
         "mpc.avoidance_params.r_drone = 20.0: must be <= 10"),
        (("[formation]", "[mpc.tuning.explicit]\nmax_iter = true\n[formation]"),
         "mpc.tuning.explicit.max_iter = True: must be an integer"),
        (("[10, 0, -5]]", "[10, 0, 'x']]"), "reference.waypoints[1][2] = 'x': must be a number"),
        (("[10, 0, -5]]", "[1e6, 0, -5]]"),
         "reference.waypoints[1][0] = 1000000.0: must be <= 100000"),
        (('shape = "polygon"', 'shape = "ring"'),
         "formation.shape = 'ring': must be one of 'polygon', 'grid', 'offsets'"),
        (("[reference]", "[[obstacles]]\nkind = 'cylinder'\ncenter = [1, 2]\nradius = -1.0\n"
                         "[reference]"), "obstacles[0].radius = -1.0: must be > 0"),
        (("[reference]", "[initial]\nshape = 'grid'\nrows = 0\ncols = 3\nspacing = 1.0\n"
                         "[reference]"), "initial.rows = 0: must be >= 1"),
        (("[reference]", "[plant]\nsubsteps = 2.5\n[reference]"),
         "plant.substeps = 2.5: must be an integer"),
        (("[reference]", "[initial]\nshape = 'offsets'\noffsets = [[0, 0, 'x']]\n[reference]"),
         "initial.offsets[0][2] = 'x': must be a number"),
        (("[reference]", "[initial]\noffsets = [[0, 0, 0]]\n[reference]"),
         "initial.offsets = [[0, 0, 0]]: needs a shape (polygon, grid or offsets)"),
        (("[reference]", "[[obstacles]]\nradius = 3\n[reference]"),
         "obstacles[0].kind = None: missing required key"),
    ],
)
def test_messages_name_the_file_the_dotted_key_and_the_value(tmp_path: Path, edit: tuple,
                                                             message: str) -> None:
    path = _write(tmp_path, MINIMAL.replace(*edit, 1))
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert str(info.value) == f"{path}: {message}"
    assert info.value.key == message.split(" = ", 1)[0]


def test_the_tables_hold_the_fields_of_the_configs_they_fill() -> None:
    from service.mpc import AvoidanceParams, Limits, Weights
    from service.scenario_file import (
        AvoidanceParamsTable,
        LimitsTable,
        MPCSettings,
        PlantTable,
        WeightsTable,
    )

    def names(cls: type) -> set[str]:
        return {f.name for f in dataclasses.fields(cls)}

    for table, cls in ((LimitsTable, Limits), (WeightsTable, Weights),
                       (AvoidanceParamsTable, AvoidanceParams), (PlantTable, PlantConfig)):
        assert set(table.model_fields) == names(cls), cls.__name__
        assert table().given() == {}
        assert cls(**table().model_dump()) == cls()     # the same defaults
    # time_budget_s is an override (the CLI's --time-budget), not a key of the file.
    assert set(MPCSettings.model_fields) == names(MPCConfig) - {"time_budget_s"}


def test_a_scenario_and_the_api_refuse_the_same_values(tmp_path: Path) -> None:
    from pydantic import ValidationError

    from service.api.models import AvoidanceParamsUpdate, LimitsUpdate

    with pytest.raises(ValidationError):
        LimitsUpdate(a_max=60.0)
    with pytest.raises(ValidationError):
        AvoidanceParamsUpdate(l_allowed=0.0)
    for table, line in (("limits", "a_max = 60.0"), ("avoidance_params", "l_allowed = 0.0")):
        path = _write(tmp_path, MINIMAL + f"[mpc.{table}]\n{line}\n")
        with pytest.raises(ScenarioError) as info:
            load_scenario(path)
        assert info.value.key == f"mpc.{table}.{line.split()[0]}"
    assert LimitsUpdate(a_max=50.0).a_max == 50.0
    assert load_scenario(_write(tmp_path, MINIMAL + "[mpc.limits]\na_max = 50\n")
                         ).mpc.limits.a_max == 50.0


def test_simulate_reports_a_bad_scenario_in_one_line_with_exit_2(tmp_path: Path, capsys) -> None:
    from service.cli import main

    path = _write(tmp_path, MINIMAL.replace("count = 3", "count = 0"))
    assert main(["simulate", str(path), "--quiet"]) == 2
    assert capsys.readouterr().err == f"error: {path}: formation.count = 0: must be >= 1\n"


def test_an_unknown_avoidance_method_is_named_with_the_known_ones(tmp_path: Path) -> None:
    from service.mpc import AVOIDANCE_METHODS

    path = _write(tmp_path, MINIMAL + "[mpc]\navoidance = 'teleport'\n")
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert str(info.value) == (f"{path}: mpc.avoidance = 'teleport': unknown avoidance method "
                               f"(known: {', '.join(AVOIDANCE_METHODS)})")

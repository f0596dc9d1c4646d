"""service.replay: the plan timeline rebuilt from an events log drives the shadow controller."""

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from service.replay import ReplayController, SampledReference, load_plan_timeline, replay_url


def test_sampled_reference_interpolates_and_holds():
    pos = np.array([[0, 0, -5], [1, 0, -5], [2, 0, -5]], float)
    vel = np.array([[10, 0, 0], [10, 0, 0], [10, 0, 0]], float)
    ref = SampledReference(0.1, pos, vel)
    assert ref.duration == pytest.approx(0.2)
    p, v = ref.sample(np.array([0.05, 0.2, 5.0]))
    np.testing.assert_allclose(p[:, 0], [0.5, 2.0, 2.0])
    np.testing.assert_allclose(v[:, 0], [10.0, 0.0, 0.0])   # at rest once it has ended


def write_events(path: Path, records: list[dict]) -> None:
    path.write_text("".join(json.dumps(r) + "\n" for r in records))


@dataclass
class FakePlayer:
    position_s: float


class FakeBridge:
    def __init__(self) -> None:
        self.replay = FakePlayer(0.0)


def test_shadow_demand_follows_the_recorded_phases(tmp_path: Path):
    tlog = tmp_path / "s.tlog"
    tlog.write_bytes(b"")
    plan = {"kind": "plan", "what": "phase", "time_scale": 2.0, "sysids": [1, 2],
            "offsets": [[1, 0, 0], [-1, 0, 0]], "dt": 0.1,
            "positions": [[0, 0, -5], [0.1, 0, -5]], "velocities": [[1, 0, 0], [1, 0, 0]]}
    write_events(tmp_path / "s.events.jsonl", [
        {"kind": "service", "t_unix": 100.0},
        {**plan, "t_unix": 105.0},
        {"kind": "mission_state", "message": "flying -> landing: land requested",
         "t_unix": 110.0},
    ])
    timeline = load_plan_timeline(tmp_path / "s.events.jsonl")
    assert [r.plan is not None for r in timeline] == [True, False]
    ctl = ReplayController(tlog, 1.0, True, FakeBridge(), owns_bridge=False)
    ctl.t0_unix = 100.0
    ctl.bridge.replay.position_s = 2.0               # before the phase started
    assert ctl.demand(0.0, {}).plan is None
    ctl.bridge.replay.position_s = 6.0               # 1 s (wall) into it, recorded at 2x
    d = ctl.demand(0.0, {})
    assert d.plan is not None and d.plan.sysids == (1, 2)
    assert d.t_ref == pytest.approx(2.0) and d.send == frozenset()   # shadow: nothing sent
    ctl.bridge.replay.position_s = 11.0              # after landing began: nothing to shadow
    assert ctl.demand(0.0, {}).plan is None
    ctl.shadow = False
    ctl.bridge.replay.position_s = 6.0
    assert ctl.demand(0.0, {}).plan is None


def test_replay_url_is_absolute(tmp_path: Path):
    from mavlink_bridge import parse_link_url

    url = replay_url(tmp_path / "a b.tlog", 2.5)
    parsed = parse_link_url(url)
    assert parsed.kind == "replay" and parsed.path == str(tmp_path / "a b.tlog")
    assert parsed.speed == 2.5

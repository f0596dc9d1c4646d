"""``formation-gcs serve --mission FILE.plan`` (service/serve_cli.py, config key ``mission``)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from test_qgc_plan import SQUARE

from service.cli import main
from service.config import ServiceConfig, load_config


def test_mission_flag_and_config_key(tmp_path: Path):
    cfg = load_config(None, {"mission": str(tmp_path / "a.plan")})
    assert cfg.mission == tmp_path / "a.plan"
    toml = tmp_path / "gcs.toml"
    toml.write_text('mission = "b.plan"\n')
    assert load_config(toml).mission == Path("b.plan")


@pytest.mark.parametrize(("text", "words"), [
    (None, "cannot read"),
    ("{not json", "cannot read"),
    (json.dumps({**SQUARE, "mission": {**SQUARE["mission"], "items": [
        {"type": "ComplexItem", "complexItemType": "survey"}]}}), "ComplexItem (survey)"),
])
def test_a_bad_plan_is_one_line_and_exit_2(tmp_path: Path, capsys, text, words):
    path = tmp_path / "m.plan"
    if text is not None:
        path.write_text(text)
    code = main(["serve", "--stub", "1", "--port", "0", "--record-dir", str(tmp_path),
                 "--mission", str(path)])
    err = capsys.readouterr().err
    assert code == 2 and words in err and "m.plan" in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert list(tmp_path.glob("*.tlog")) == []          # nothing was started


async def test_a_large_stub_fleet_is_split_over_stub_processes(monkeypatch):
    from service import serve_cli

    calls = []

    async def fake_exec(*args, **kwargs):
        calls.append(args)
        return object()

    monkeypatch.setattr(serve_cli.asyncio, "create_subprocess_exec", fake_exec)
    cfg = ServiceConfig(stub=128 - 28, stub_base_port=15000)
    procs = await serve_cli.start_stub_processes(cfg)
    assert len(procs) == 4
    shares = [(int(a[a.index("--first-sysid") + 1]), int(a[a.index("--count") + 1]),
               int(a[a.index("--base-port") + 1])) for a in calls]
    assert shares == [(1, 32, 15000), (33, 32, 15032), (65, 32, 15064), (97, 4, 15096)]


def test_serve_reads_the_scenario_file_once_and_hands_it_to_the_runtime(tmp_path: Path,
                                                                        monkeypatch):
    """check_serve_config parses the scenario (its errors are usage errors); the Runtime
    flies that parsed scenario and reads no file of its own."""
    import service.scenario
    from service.runtime import Runtime

    loads = []
    load = service.scenario.load_scenario

    def counted(name, **overrides):
        loads.append(name)
        return load(name, **overrides)

    started = []

    async def start(self):
        started.append(self)
        raise KeyboardInterrupt       # the operator's Ctrl-C, before anything is opened

    monkeypatch.setattr(service.scenario, "load_scenario", counted)
    monkeypatch.setattr(Runtime, "start", start)
    code = main(["serve", "--connect", "udpin://127.0.0.1:1", "--port", "0",
                 "--record-dir", str(tmp_path), "--scenario", "forest",
                 "--avoidance", "log-barrier"])
    assert code == 0 and loads == ["forest"]
    (runtime,) = started
    assert runtime.scenario.name == "forest"
    assert runtime.settings.config.avoidance == "log-barrier"      # the override, parsed once
    assert runtime.obstacles.count("scenario") == len(runtime.scenario.obstacles) > 0


def test_a_runtime_is_not_started_without_the_scenario_its_config_names():
    from service.runtime import Runtime

    with pytest.raises(ValueError, match=r"config\.scenario 'case2' names a scenario: give "
                                         r"the Runtime it parsed"):
        Runtime(ServiceConfig(scenario="case2", record=False))


@pytest.mark.parametrize("origin", [None, (47.4, 8.5, 400.0)])
def test_stubs_anchor_the_fleet_frame_at_their_first_home(tmp_path: Path, monkeypatch, origin):
    """Without a configured origin the fleet frame was anchored at whichever vehicle's fix came
    first: with 64 stubs vehicle 1 in one run, vehicle 33 (160 m east) in the next, and the
    scenario's obstacles moved with it. `--stub` anchors it at the stubs' first home; a
    configured origin is kept."""
    from service.runtime import Runtime
    from sim_sitl_stub.config import StubConfig

    started = []

    async def start(self):
        started.append(self)
        raise KeyboardInterrupt

    monkeypatch.setattr(Runtime, "start", start)
    args = ["serve", "--stub", "64", "--port", "0", "--record-dir", str(tmp_path),
            "--scenario", "swarm64"]
    if origin is not None:
        toml = tmp_path / "gcs.toml"
        toml.write_text(f"origin = {list(origin)}\n")
        args += ["--config", str(toml)]
    assert main(args) == 0
    (runtime,) = started
    assert runtime.config.origin == (origin or StubConfig().home)

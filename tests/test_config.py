"""service.config: typed, frozen config whose errors name the key and the value."""

from pathlib import Path

import pytest

from service.config import ServiceConfig, ServiceConfigError, build_config, is_loopback, load_config


def test_defaults_are_loopback_real_time():
    cfg = ServiceConfig()
    assert cfg.host == "127.0.0.1" and not cfg.auth_required
    assert cfg.tick_period_s == pytest.approx(0.1)
    assert cfg.wall_period_s == pytest.approx(0.1)
    assert cfg.deadline_s == pytest.approx(0.08)


def test_time_scale_shortens_the_wall_period_not_the_mpc_step():
    cfg = ServiceConfig(tick_hz=10.0, time_scale=4.0)
    assert cfg.tick_period_s == pytest.approx(0.1)
    assert cfg.wall_period_s == pytest.approx(0.025)


@pytest.mark.parametrize(("key", "value"), [
    ("tick_hz", -1.0), ("time_scale", 0.0), ("port", 70000), ("stub", -2),
    ("autopilot", "inav"), ("deadline_fraction", 1.5), ("formation", "flock"),
])
def test_bad_values_name_key_and_value(key, value):
    with pytest.raises(ServiceConfigError) as info:
        build_config({key: value})
    assert info.value.key == key
    assert key in str(info.value) and repr(value) in str(info.value)


def test_unknown_key_is_refused_by_name():
    with pytest.raises(ServiceConfigError, match="'tick_rate'"):
        build_config({"tick_rate": 10})


def test_wrong_type_is_refused():
    with pytest.raises(ServiceConfigError, match=r"'port' = '80'"):
        build_config({"port": "80"})


def test_toml_file_and_overrides(tmp_path: Path):
    path = tmp_path / "gcs.toml"
    path.write_text('[service]\nhost = "0.0.0.0"\ntick_hz = 20\nlinks = ["udpin://0.0.0.0:14540"]\n')
    cfg = load_config(path, {"tick_hz": 5.0, "port": None})
    assert cfg.host == "0.0.0.0" and cfg.auth_required
    assert cfg.tick_hz == 5.0           # the flag wins over the file
    assert cfg.port == 8000             # a flag left unset does not override
    assert cfg.links == ("udpin://0.0.0.0:14540",)


def test_bad_toml_names_the_file(tmp_path: Path):
    path = tmp_path / "bad.toml"
    path.write_text("tick_hz = = 3")
    with pytest.raises(ServiceConfigError, match=r"bad\.toml, line 1, column 11: invalid TOML"):
        load_config(path)


def test_misspelled_key_suggests_the_known_one(tmp_path: Path):
    path = tmp_path / "gcs.toml"
    path.write_text("[service]\ntick_hzz = 20\n")
    with pytest.raises(ServiceConfigError) as info:
        load_config(path)
    assert str(info.value) == f"{path}: unknown config key 'tick_hzz' (did you mean 'tick_hz'?)"
    assert info.value.key == "tick_hzz"


def test_stub_and_links_are_exclusive():
    with pytest.raises(ServiceConfigError, match="links"):
        ServiceConfig(stub=2, links=("udpin://0.0.0.0:14540",))


def test_loopback_detection():
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.10")


def test_mission_policies_from_toml_and_cli(tmp_path: Path):
    import argparse

    from service.serve_cli import add_serve_parser, config_from_args

    path = tmp_path / "gcs.toml"
    path.write_text("[service]\nreengage = false\nmin_vehicles = 3\njoin_speed = 0.5\n")
    cfg = load_config(path)
    assert (cfg.reengage, cfg.min_vehicles, cfg.join_speed) == (False, 3, 0.5)
    parser = argparse.ArgumentParser()
    add_serve_parser(parser.add_subparsers())
    assert config_from_args(parser.parse_args(["serve"])).reengage is True
    args = parser.parse_args(["serve", "--config", str(path), "--reengage"])
    assert config_from_args(args).reengage is True                 # the flag wins
    with pytest.raises(ServiceConfigError, match="min_vehicles"):
        build_config({"min_vehicles": 0})
    with pytest.raises(ServiceConfigError, match="reengage"):
        build_config({"reengage": "yes"})


def test_delay_compensation_on_by_default_off_by_flag_or_key():
    import argparse

    from service.serve_cli import add_serve_parser, config_from_args

    assert ServiceConfig().delay_compensation is True
    assert build_config({"delay_compensation": False}).delay_compensation is False
    with pytest.raises(ServiceConfigError, match="'delay_compensation' = 'no'"):
        build_config({"delay_compensation": "no"})
    parser = argparse.ArgumentParser()
    add_serve_parser(parser.add_subparsers())
    assert config_from_args(parser.parse_args(["serve"])).delay_compensation is True
    args = parser.parse_args(["serve", "--no-delay-compensation"])
    assert config_from_args(args).delay_compensation is False


def test_vehicles_key_pins_the_fleet():
    assert build_config({"vehicles": "1, 2,4"}).vehicles == (1, 2, 4)
    assert build_config({"vehicles": [3]}).vehicles == (3,)
    for bad in ("1,1", "0", "a,b", [255]):
        with pytest.raises(ServiceConfigError, match="vehicles"):
            build_config({"vehicles": bad})
    assert build_config({"signing_key_file": "k.bin"}).signing_key_file.name == "k.bin"


def test_state_estimation_on_by_default_off_by_flag_or_key():
    import argparse

    from service.serve_cli import add_serve_parser, config_from_args

    assert ServiceConfig().state_estimation is True
    assert build_config({"state_estimation": False}).state_estimation is False
    with pytest.raises(ServiceConfigError, match="'state_estimation' = 'no'"):
        build_config({"state_estimation": "no"})
    parser = argparse.ArgumentParser()
    add_serve_parser(parser.add_subparsers())
    assert config_from_args(parser.parse_args(["serve"])).state_estimation is True
    args = parser.parse_args(["serve", "--no-state-estimation"])
    assert config_from_args(args).state_estimation is False


@pytest.mark.parametrize(("line", "message"), [
    ("tick_hz = -3", "tick_hz = -3: must be > 0"),
    ('port = "80"', "port = '80': must be an integer"),
    ("deadline_fraction = 0.01", "deadline_fraction = 0.01: must be >= 0.05"),
    ('controller = "central"',
     "controller = 'central': must be one of 'centralized' or 'distributed'"),
    ("vehicles = [1, 300]", "vehicles = [1, 300]: must be <= 254"),
    ('token = "short"', "token = '***': must be at least 8 characters"),
    ("record = 1", "record = 1: must be true or false"),
    ('links = ["udpin://0.0.0.0:14540", "nowhere"]',
     "links = 'nowhere': must be a URL like udpin://0.0.0.0:14540"),
    ("origin = [47.4, 8.5]", "origin = [47.4, 8.5]: must be [lat, lon, alt_amsl]"),
])
def test_file_errors_name_the_file_the_key_and_the_value(tmp_path: Path, line: str, message: str):
    path = tmp_path / "gcs.toml"
    path.write_text(f"[service]\n{line}\n")
    with pytest.raises(ServiceConfigError) as info:
        load_config(path)
    assert str(info.value) == f"{path}: {message}"
    assert info.value.source == str(path) and message.startswith(info.value.key)


def test_a_bad_flag_is_not_blamed_on_the_file(tmp_path: Path):
    path = tmp_path / "gcs.toml"
    path.write_text("tick_hz = 20\nport = 8100\n")
    with pytest.raises(ServiceConfigError) as info:
        load_config(path, {"tick_hz": -1.0})
    assert str(info.value) == "config key 'tick_hz' = -1.0: must be > 0"
    assert info.value.source is None


def test_a_config_is_frozen_and_replace_validates_again():
    import dataclasses

    cfg = ServiceConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.port = 1  # type: ignore[misc]
    assert dataclasses.replace(cfg, stub=3).stub == 3
    with pytest.raises(ServiceConfigError, match=r"'port' = -1: must be >= 0"):
        dataclasses.replace(cfg, port=-1)


def test_the_example_in_the_docs_loads(tmp_path: Path):
    text = (Path(__file__).parents[1] / "docs" / "service.md").read_text(encoding="utf-8")
    block = text.split("```toml\n", 1)[1].split("```", 1)[0]
    path = tmp_path / "docs.toml"
    path.write_text(block)
    cfg = load_config(path)
    assert cfg.vehicles == (1, 2, 3, 4) and len(cfg.links) == 2 and cfg.auth_required
    assert cfg.signing_key_file == Path("/etc/formation-gcs/mavlink.key")


def test_serve_reports_a_bad_config_file_in_one_line_with_exit_2(tmp_path: Path, capsys):
    from service.cli import main

    path = tmp_path / "gcs.toml"
    path.write_text("[service]\nmin_vehicles = 0\n")
    assert main(["serve", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert err == f"error: formation-gcs serve: {path}: min_vehicles = 0: must be >= 1\n"


def test_controller_engine_workers_and_ray_address_from_flags_or_file():
    cfg = load_config(None, {"controller": "distributed", "engine": "ray", "workers": 4,
                             "ray_address": "10.0.0.1:6379", "stub": 128})
    assert (cfg.controller, cfg.engine, cfg.workers, cfg.ray_address, cfg.stub) == (
        "distributed", "ray", 4, "10.0.0.1:6379", 128)
    for key, value in (("engine", "carrier-pigeon"), ("workers", 0), ("workers", "2"),
                       ("controller", 3), ("stub", 129)):
        with pytest.raises(ServiceConfigError, match=key):
            build_config({key: value})

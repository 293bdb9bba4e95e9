"""Daemon config: the shipped example loads; every bad value names its key."""

from pathlib import Path

import pytest

from asfm.daemon.config import ConfigError, load_config

ROOT = Path(__file__).resolve().parents[1]


def test_shipped_example_config_loads_and_sets_the_tick():
    cfg = load_config(ROOT / "deploy" / "asfm.toml")
    assert cfg.control.rate_hz == 50.0 and cfg.model.dt_s == pytest.approx(0.02)
    assert cfg.model.guards.escape_speed_mps == 1.5


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ({"model": {"shaping": {"max_jerk": 1.0}}}, "model.shaping.max_jerk: unknown key"),
        ({"control": {"rate_hz": "fast"}}, "control.rate_hz: expected a number"),
        ({"control": {"rate_hz": 0}}, "control.rate_hz: must be > 0"),
        ({"model": {"drone_person": "bird"}}, "model.drone_person: unknown preset 'bird'"),
        ({"model": {"guards": {"fence_min": [0, 0]}}}, "model.guards.fence_min: expected a list of 3"),
        ({"supervisor": {"auto_takeoff": "yes"}}, "supervisor.auto_takeoff: expected true or false"),
        ({"site": "my site"}, "site 'my site' must be one key chunk"),
        ({"mavlink": {"command_retries": 1.5}}, "mavlink.command_retries: expected an integer"),
        ({"model": {"guards": {"escape_speed_mps": -1.5}}}, "model.guards.escape_speed_mps: must be ≥ 0"),
        ({"model": {"guards": {"give_way_gain": -1}}}, "model.guards.give_way_gain: must be ≥ 0"),
        ({"model": {"beta": -0.6}}, "model.beta: must be ≥ 0"),
        ({"model": {"companion": {"heading_rate_max_radps": -1}}},
         "model.companion.heading_rate_max_radps: must be ≥ 0"),
    ],
)
def test_bad_values_name_the_key(override, message):
    with pytest.raises(ConfigError) as exc:
        load_config(overrides=override)
    assert str(exc.value).startswith(message)


def test_bad_toml_and_missing_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("site = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.toml")


def test_cli_run_reports_config_error(tmp_path, capsys):
    from asfm.cli.main import main

    cfg = tmp_path / "c.toml"
    cfg.write_text("[control]\nrate_hz = -1\n")
    assert main(["run", "--config", str(cfg)]) == 2
    assert "control.rate_hz: must be > 0" in capsys.readouterr().err


def test_demo_names_a_bad_scenario_before_starting_anything(capsys):
    from asfm.cli.main import main

    assert main(["demo", "--scenario", "no-such-scene", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "scenario 'no-such-scene'" in err and "promenade" in err

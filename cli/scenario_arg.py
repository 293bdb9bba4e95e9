"""Scenario lookup for CLI arguments: a shipped name or a TOML path, errors as CliError."""

from __future__ import annotations

from .common import CliError


def scenario_from_arg(value: str):
    from asfm.sim.scenario import ScenarioError, load_scenario

    try:
        return load_scenario(value)
    except (ScenarioError, FileNotFoundError) as exc:
        raise CliError(f"scenario {value!r}: {exc}") from None

"""The drone and its own human: the way to a swung companion point goes round them.

In the sweep's arena with nobody else (density 0), the human walks random waypoints and turns
24–115° at each; the companion point swings round them, and a drone flying straight to it cuts
through them (bench/RESULTS.md, the crowd section). With ``companion.around_radius_m`` the way goes
round them; and the approach braking towards them allows for the vehicle's reaction time
(``guards.approach_reaction_human_s``). Each gives fewer floor breaches and contacts with the
human, on the same seeds, in the batched world that flies the daemon's controller step and the
sweep's vehicle.
"""

from __future__ import annotations

import dataclasses

from asfm.daemon.model.params import ControllerParams
from asfm.sim.scenario import load_scenario
from asfm.sim.sweep import BatchSpec, run_batch

SEEDS = tuple(range(3000, 3032))


def _fly(radius_m: float, reaction_s: float = 0.0) -> dict:
    """The sweep's figures on SEEDS with the way round the human at ``radius_m`` and the approach
    braking towards them allowing ``reaction_s``."""
    base = ControllerParams()
    c = dataclasses.replace(base, companion=dataclasses.replace(base.companion, around_radius_m=radius_m),
                            guards=dataclasses.replace(base.guards, approach_reaction_human_s=reaction_s))
    rows = run_batch(BatchSpec("asfm_pred", 0.0, SEEDS, load_scenario("sweep"), 60.0, 0.05, c))
    return {k: sum(r[k] for r in rows) for k in ("floor_breaches", "contacts", "breaches_drone_closed")} | {
        "close": sum(r["min_separation_m"] < 0.3 for r in rows)}


def test_each_lever_comes_into_the_humans_space_less_often_and_both_least():
    # 32 seeds, 60 s each (breaches, the drone closing, contacts): straight and unbraked 23, 17,
    # 11; round them 18, 13, 7; braking for the vehicle's reaction 16, 8, 5; both 15, 9, 5
    neither = _fly(0.0, 0.0)
    assert neither["contacts"] >= 4  # the failure is there to be fixed on these seeds
    for lever in (_fly(0.9, 0.0), _fly(0.0, 0.65)):
        assert lever["contacts"] < neither["contacts"]
        assert lever["breaches_drone_closed"] < neither["breaches_drone_closed"]
        assert lever["floor_breaches"] < neither["floor_breaches"]
        assert lever["close"] < neither["close"]
    both = _fly(0.9, 0.65)  # the shipped defaults
    assert ControllerParams().companion.around_radius_m == 0.9
    assert ControllerParams().guards.approach_reaction_human_s == 0.65
    assert both["contacts"] <= neither["contacts"] // 2
    assert both["floor_breaches"] <= 2 * neither["floor_breaches"] // 3

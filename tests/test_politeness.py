"""The drone and its own human: the way to a swung companion point goes round them.

In the sweep's arena with nobody else (density 0), the human walks random waypoints and turns
24–115° at each; the companion point swings round them, and a drone flying straight to it cuts
through them (bench/RESULTS.md, the crowd section). With ``companion.around_radius_m`` the way goes
round them: fewer floor breaches and contacts with the human, on the same seeds, in the batched
world that flies the daemon's controller step and the sweep's vehicle.
"""

from __future__ import annotations

import dataclasses

from asfm.daemon.model.params import ControllerParams
from asfm.sim.scenario import load_scenario
from asfm.sim.sweep import BatchSpec, run_batch

SEEDS = tuple(range(3000, 3032))


def _fly(radius_m: float) -> dict:
    base = ControllerParams()
    c = dataclasses.replace(base, companion=dataclasses.replace(base.companion, around_radius_m=radius_m))
    rows = run_batch(BatchSpec("asfm_pred", 0.0, SEEDS, load_scenario("sweep"), 60.0, 0.05, c))
    return {k: sum(r[k] for r in rows) for k in ("floor_breaches", "contacts", "breaches_drone_closed")} | {
        "close": sum(r["min_separation_m"] < 0.3 for r in rows)}


def test_the_way_round_the_human_comes_into_their_space_less_often():
    # 32 seeds, 60 s each: straight 23 breaches (17 the drone closed), 11 contacts; round 18 (13), 7
    straight, around = _fly(0.0), _fly(0.9)
    assert straight["contacts"] >= 4  # the failure is there to be fixed on these seeds
    assert around["contacts"] < straight["contacts"]
    assert around["breaches_drone_closed"] < straight["breaches_drone_closed"]
    assert around["floor_breaches"] < straight["floor_breaches"]
    assert around["close"] < straight["close"]

"""The drone and its own human: the way to a swung companion point goes round them.

In the sweep's arena with nobody else (density 0), the human walks random waypoints and turns
24–115° at each; the companion point swings round them (at once for a classic walker, the human
these levers were measured on; over a second or two for the shipped human, who turns as real
walkers do), and a drone flying straight to it cuts
through them (bench/RESULTS.md, the crowd section). With ``companion.around_radius_m`` the way goes
round them; and the approach braking towards them allows for the vehicle's reaction time
(``guards.approach_reaction_human_s``). Together they give fewer floor breaches and contacts with
the human, on the same seeds, in the batched world that flies the daemon's controller step and
the sweep's vehicle.
"""

from __future__ import annotations

import dataclasses

import pytest

from asfm.daemon.model.params import ControllerParams
from asfm.sim.crowd import CrowdParams
from asfm.sim.scenario import load_scenario
from asfm.sim.sweep import BatchSpec, run_batch

SEEDS = tuple(range(3000, 3128))


def _fly(radius_m: float, reaction_s: float = 0.0) -> dict:
    """The sweep's figures on SEEDS with the way round the human at ``radius_m`` and the approach
    braking towards them allowing ``reaction_s``."""
    base = ControllerParams()
    c = dataclasses.replace(base, companion=dataclasses.replace(base.companion, around_radius_m=radius_m),
                            guards=dataclasses.replace(base.guards, approach_reaction_human_s=reaction_s))
    rows = run_batch(BatchSpec("asfm_pred", 0.0, SEEDS, load_scenario("sweep"), 60.0, 0.05, c))
    return {k: sum(r[k] for r in rows) for k in ("floor_breaches", "contacts", "breaches_drone_closed")} | {
        "close": sum(r["min_separation_m"] < 0.3 for r in rows)}


def _classic_human(monkeypatch) -> None:
    """The world's crowd with the accompanied human a classic walker (its intention changes at
    once: ``CrowdParams.human_desired_accel_mps2`` 0), the human these levers were measured on."""
    make = CrowdParams.for_reaction.__func__
    monkeypatch.setattr(CrowdParams, "for_reaction", classmethod(
        lambda cls, reaction, **fields: make(cls, reaction, **{"human_desired_accel_mps2": 0.0, **fields})))


@pytest.mark.slow
def test_the_two_levers_halve_the_contacts_with_a_human_who_turns_at_once(monkeypatch):
    # 128 seeds, 60 s each (breaches, the drone closing, contacts): neither lever 108, 78, 44; the
    # shipped defaults 72, 42, 21 (bench/RESULTS.md has each lever alone)
    _classic_human(monkeypatch)
    assert ControllerParams().companion.around_radius_m == 0.9
    assert ControllerParams().guards.approach_reaction_human_s == 0.65
    neither, both = _fly(0.0, 0.0), _fly(0.9, 0.65)
    assert neither["contacts"] >= 20  # the failure is there to be fixed on these seeds
    assert both["contacts"] <= 0.6 * neither["contacts"]
    assert both["floor_breaches"] <= 0.8 * neither["floor_breaches"]
    assert both["breaches_drone_closed"] <= 0.7 * neither["breaches_drone_closed"]
    assert both["close"] < neither["close"]


@pytest.mark.slow
def test_a_human_who_turns_like_a_real_walker_is_never_touched_on_these_seeds():
    """The shipped crowd: the human's sharp turns peak as real walkers' do (a_w 0.5 m/s²,
    bench/human_turns.py). On the seeds where the classic human was touched 21 times with the
    levers on, nobody comes inside 0.3 m (bench/RESULTS.md, "The accompanied human turns like a
    real walker": 0 contacts in 556 experiments at 0 /m²)."""
    assert CrowdParams().human_desired_accel_mps2 == 0.5
    shipped = _fly(0.9, 0.65)
    assert shipped["contacts"] == 0 and shipped["close"] == 0
    assert shipped["floor_breaches"] <= 2

"""The APF baseline: its fields against hand-computed values, and that it accompanies."""

from __future__ import annotations

import numpy as np
import pytest

from asfm.daemon.controller import ControllerState, Scene, empty_scene_arrays
from asfm.daemon.model.params import ControllerParams
from asfm.sim.apf import ApfParams, attraction, repulsion, step
from asfm.sim.world import ConstantVelocityPredictor, World


def test_attraction_is_linear_then_saturated():
    r = np.zeros(3)
    np.testing.assert_allclose(attraction(r, np.array([1.0, 0.0, 0.0]), 2.0, 2.0), [2.0, 0.0, 0.0])
    np.testing.assert_allclose(attraction(r, np.array([0.0, 0.0, -0.5]), 2.0, 2.0), [0.0, 0.0, -1.0])
    np.testing.assert_allclose(attraction(r, np.array([10.0, 0.0, 0.0]), 2.0, 2.0), [4.0, 0.0, 0.0])


def test_repulsion_matches_the_formula_and_vanishes_beyond_rho0():
    n = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    # η (1/ρ − 1/ρ0) / ρ² = 0.3 · (2 − 1) · 4 = 1.2 at ρ = 0.5, ρ0 = 1; nothing at ρ = 1.2.
    np.testing.assert_allclose(repulsion(np.array([0.5, 1.2]), n, None, 0.3, 1.0, 0.05), [1.2, 0.0, 0.0])
    # Floor at rho_min keeps contact finite: ρ = 0 acts as ρ = 0.05.
    v = repulsion(np.array([0.0]), n[:1], None, 0.3, 1.0, 0.05)
    assert v[0] == pytest.approx(0.3 * (20 - 1) / 0.0025)
    np.testing.assert_allclose(repulsion(np.array([0.5]), n[:1], np.array([False]), 0.3, 1.0, 0.05), 0.0)


def _scene(drone, people):
    extra = empty_scene_arrays()
    ppl = np.array(people, dtype=float).reshape(-1, 3)
    extra.update(people_pos=ppl, people_mask=np.ones(len(ppl), dtype=bool))
    hist = np.stack([np.zeros(8), np.zeros(8)], axis=-1)
    return Scene(
        drone_pos=np.array(drone, dtype=float),
        drone_vel=np.zeros(3),
        human_pos=np.zeros(3),
        human_vel=np.zeros(3),
        human_history=hist,
        **extra,
    )


def test_step_sums_the_fields_of_people_and_the_goal():
    params = ControllerParams(dt_s=0.05)
    apf = ApfParams(xi=1.0, eta=0.3, rho0_m=1.0, saturation_m=5.0, pred_weight=0.0)
    scene = _scene([3.0, 0.5, 1.0], [[3.5, 0.5, 0.0]])  # a pedestrian 0.5 m east of the drone
    state = ControllerState.initial(scene, params)
    out, _ = step(scene, state, params, apf, ConstantVelocityPredictor())
    np.testing.assert_allclose(out.f_people, [-1.2, 0.0, 0.0], atol=1e-12)  # human 3 m away: out of ρ0
    np.testing.assert_allclose(out.f_goal, out.companion - scene.drone_pos, atol=1e-12)
    np.testing.assert_allclose(out.f_total, out.f_goal + out.f_people, atol=1e-12)
    assert not out.floor_active and not out.fence_clamped  # guards off by default


def test_apf_drone_accompanies_the_human_in_an_empty_scene():
    w = World("empty", experiments=1, method="apf")
    err = []
    for _ in range(int(30 / 0.05)):
        w.step()
        err.append(float(np.linalg.norm(w.drone_pos[0] - w.companion_point()[0])))
    assert np.median(err[200:]) < 0.6

"""The compiled crowd kernels (asfm.sim.crowd_kernels) compute what the numpy path computes."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from asfm.sim import crowd_kernels
from asfm.sim.crowd import Crowd, CrowdParams, crowd_accel, find_neighbours, perceived_density

pytestmark = pytest.mark.skipif(crowd_kernels.numba is None, reason="numba is not installed")


def _scene(seed: int, E: int = 6, A: int = 50):
    """A crowd with the awkward cases in it: coincident walkers (one still, one moving), masked
    agents, a drone above heads, one at head height and one on the floor, and a missing drone."""
    rng = np.random.default_rng(seed)
    pos = np.zeros((E, A, 3))
    pos[..., :2] = rng.uniform(0, 10, (E, A, 2))
    vel = np.zeros((E, A, 3))
    vel[..., :2] = rng.normal(0, 1, (E, A, 2))
    pos[0, 2, :2] = pos[0, 1, :2]
    vel[0, 1] = 0.0  # still and coincident: backs off along +x
    pos[1, 4, :2] = pos[1, 3, :2]  # coincident and moving: backs off along −ê
    vel[E - 1, 5, :2] = 0.01  # below the anisotropy's still speed
    goal = np.zeros((E, A, 3))
    goal[..., :2] = rng.uniform(0, 10, (E, A, 2))
    goal[E - 1, 7] = pos[E - 1, 7]  # at its goal
    v0 = rng.uniform(0.8, 1.6, (E, A))
    mask = rng.random((E, A)) > 0.15
    mask[:, 0] = True
    drone = np.zeros((E, 3))
    drone[:, :2] = pos[:, 0, :2] + rng.normal(0, 0.8, (E, 2))
    drone[:, 2] = [2.5, 1.8, 0.0, 1.0, 3.0, 1.2][:E] if E <= 6 else rng.uniform(0, 3, E)
    drone_mask = np.ones(E, dtype=bool)
    drone_mask[-1] = False
    scale = rng.uniform(0.3, 1.0, (E, A))
    return pos, vel, goal, v0, mask, drone, drone_mask, scale


def _obstacles(pos):
    """Two pillars and two boxes (one padding row each), walkers inside, on a face, on an axis."""
    E = pos.shape[0]
    cyl = np.tile([[5.0, 5.0, 0.4, 2.0], [2.0, 8.0, 0.3, 1.0], [0.0, 0.0, 0.0, 0.0]], (E, 1, 1))
    box = np.tile([[6.0, 1.0, 0.0, 7.5, 2.0, 2.0], [1.0, 3.0, 0.0, 2.0, 4.0, 0.5],
                   [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]], (E, 1, 1))
    pos[:, 10, :2] = (5.0, 5.0)  # on a pillar's axis
    pos[:, 11, :2] = (5.2, 5.1)  # inside a pillar
    pos[:, 12, :2] = (6.5, 1.4)  # inside a box
    pos[:, 13, :2] = (7.5, 1.5)  # on a box's face
    pos[:, 14, :2] = (1.2, 3.9)  # inside a low box
    pos[:, 15, :2] = (7.9, 2.3)  # near a box's corner
    cm = np.tile([True, True, False], (E, 1))
    return dict(cylinders=cyl, cylinders_mask=cm, boxes=box, boxes_mask=cm.copy())


@pytest.mark.parametrize("reaction", ["attentive", "weak", "oblivious"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_kernel_equals_the_numpy_path_to_rounding(seed, reaction):
    pos, vel, goal, v0, mask, drone, drone_mask, scale = _scene(seed)
    p = CrowdParams.for_reaction(reaction)
    idx, valid = find_neighbours(pos[..., :2], mask, p)
    kw = dict(person_scale=scale, drone_pos=drone, drone_mask=drone_mask, **_obstacles(pos))
    a_np = crowd_accel(pos, vel, goal, v0, mask, idx, valid, p, jit=False, **kw)
    a_jit = crowd_accel(pos, vel, goal, v0, mask, idx, valid, p, jit=True, **kw)
    assert np.abs(a_np).max() > 1.0  # the scene has forces in it
    np.testing.assert_allclose(a_jit, a_np, rtol=0, atol=1e-12)
    # and with no drone and no person scale at all
    a_np = crowd_accel(pos, vel, goal, v0, mask, idx, valid, p, jit=False)
    a_jit = crowd_accel(pos, vel, goal, v0, mask, idx, valid, p, jit=True)
    np.testing.assert_allclose(a_jit, a_np, rtol=0, atol=1e-12)


def test_the_kernel_changes_when_a_force_does():
    """Guards the comparison above against two paths that ignore the same input."""
    pos, vel, goal, v0, mask, drone, drone_mask, scale = _scene(3)
    p = CrowdParams()
    idx, valid = find_neighbours(pos[..., :2], mask, p)
    base = crowd_accel(pos, vel, goal, v0, mask, idx, valid, p, jit=True, drone_pos=drone)
    moved = drone.copy()
    moved[0, :2] = pos[0, 0, :2] + [0.3, 0.0]
    moved[0, 2] = 1.0
    other = crowd_accel(pos, vel, goal, v0, mask, idx, valid, p, jit=True, drone_pos=moved)
    assert np.abs(other[0, 0] - base[0, 0]).max() > 0.1  # the human feels its drone
    np.testing.assert_array_equal(other[1:], base[1:])
    walled = crowd_accel(pos, vel, goal, v0, mask, idx, valid, p, jit=True, drone_pos=drone,
                         **_obstacles(pos))
    for i in range(10, 16):  # each walker placed at an obstacle feels it
        live = mask[:, i]
        assert (np.abs(walled[live, i] - base[live, i]).max(axis=-1) > 0.05).all()


def test_the_density_count_equals_the_numpy_path(monkeypatch):
    pos, _, _, _, mask, *_ = _scene(4, E=4, A=80)
    p = CrowdParams()
    idx, valid = find_neighbours(pos[..., :2], mask, p)
    rho_jit = perceived_density(pos, mask, idx, valid, p.density_radius_m)
    monkeypatch.setattr(crowd_kernels, "ENABLED", False)
    rho_np = perceived_density(pos, mask, idx, valid, p.density_radius_m)
    assert rho_np.max() > 0.3
    np.testing.assert_array_equal(rho_jit, rho_np)


def test_a_crowd_walks_the_same_with_and_without_the_kernel(monkeypatch):
    """40 steps (2 s) of a dense crowd with a drone: positions within 1e-9 m of the numpy path."""
    pos, vel, goal, v0, mask, drone, drone_mask, _ = _scene(5, E=3, A=60)

    obstacles = _obstacles(pos)

    def walk():
        c = Crowd(pos, vel, goal, v0, mask)
        for _ in range(40):
            c.step(0.05, drone_pos=drone, drone_mask=drone_mask, **obstacles)
        return c

    with_jit = walk()
    monkeypatch.setattr(crowd_kernels, "ENABLED", False)
    without = walk()
    moved = np.abs(with_jit.pos - pos)[mask].max()
    assert moved > 1.0
    np.testing.assert_allclose(with_jit.pos, without.pos, rtol=0, atol=1e-9)
    np.testing.assert_allclose(with_jit.density, without.density, rtol=0, atol=1e-9)


def test_asfm_no_jit_selects_the_numpy_path():
    code = "from asfm.sim import crowd_kernels as k; print(k.ENABLED)"
    env = {**os.environ, "ASFM_NO_JIT": "1"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
    env.pop("ASFM_NO_JIT")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True"


@pytest.mark.parametrize("jit", [True, False])
def test_a_step_refuses_an_unknown_keyword_on_either_path(jit):
    pos, vel, goal, v0, mask, *_ = _scene(6, E=2, A=20)
    with pytest.raises(TypeError, match="drone_posx"):
        Crowd(pos, vel, goal, v0, mask).step(0.05, jit=jit, drone_posx=np.zeros((2, 3)))


@pytest.mark.parametrize("seed", [0, 3])
def test_several_drones_each_with_its_own_human_on_both_paths(seed):
    pos, vel, goal, v0, mask, drone, drone_mask, scale = _scene(seed)
    E = pos.shape[0]
    rng = np.random.default_rng(seed + 100)
    drones = np.stack([drone, drone + [0.4, -0.3, 0.0], np.zeros((E, 3))], axis=1)
    drones[:, 1, :2] = pos[:, 1, :2] + rng.normal(0, 0.5, (E, 2))  # drone 1 beside agent 1, its human
    drones[:, 2, :2] = pos[:, 2, :2] + 0.3
    drones[:, 2, 2] = 1.5
    live = np.ones((E, 3), dtype=bool)
    live[0, 1] = live[2, 2] = False
    owner = np.array([0, 1, -1])  # drone 2 accompanies no one in the crowd
    mask[:, :3] = True
    p = CrowdParams.for_reaction("attentive")
    assert p.human_drone is not None and p.human_drone != p.drone  # the owners' set differs
    idx, valid = find_neighbours(pos[..., :2], mask, p)
    kw = dict(person_scale=scale, drone_pos=drones, drone_mask=live, drone_owner=owner, **_obstacles(pos))
    a_np = crowd_accel(pos, vel, goal, v0, mask, idx, valid, p, jit=False, **kw)
    a_jit = crowd_accel(pos, vel, goal, v0, mask, idx, valid, p, jit=True, **kw)
    np.testing.assert_allclose(a_jit, a_np, rtol=0, atol=1e-12)
    # the drones' terms are the sum of each drone alone: drone k's owner reacts with the human's set
    base = crowd_accel(pos, vel, goal, v0, mask, idx, valid, p, jit=True, person_scale=scale,
                       **_obstacles(pos))
    total = base.copy()
    for k in range(3):
        one = crowd_accel(pos, vel, goal, v0, mask, idx, valid, p, jit=True, person_scale=scale,
                          drone_pos=drones[:, k:k + 1], drone_mask=live[:, k:k + 1],
                          drone_owner=owner[k:k + 1], **_obstacles(pos))
        total += one - base
    np.testing.assert_allclose(a_jit, total, rtol=0, atol=1e-9)
    assert np.abs(a_jit - base).max() > 0.1  # the drones push


def test_one_drone_as_e_by_3_or_e_by_1_by_3_is_the_same_step():
    pos, vel, goal, v0, mask, drone, drone_mask, scale = _scene(4)
    p = CrowdParams()
    idx, valid = find_neighbours(pos[..., :2], mask, p)
    for jit in (True, False):
        a = crowd_accel(pos, vel, goal, v0, mask, idx, valid, p, jit=jit, drone_pos=drone,
                        drone_mask=drone_mask)
        b = crowd_accel(pos, vel, goal, v0, mask, idx, valid, p, jit=jit, drone_pos=drone[:, None],
                        drone_mask=drone_mask[:, None], drone_owner=[0])
        np.testing.assert_array_equal(a, b)

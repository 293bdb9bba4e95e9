"""The vehicle response model shared by the simulated vehicle, the sweep's world and the
controller's anticipation of its own vehicle (daemon/model/response.py, AnticipationParams)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from asfm.daemon.config import ConfigError, load_config
from asfm.daemon.controller import step
from asfm.daemon.model.guards import geofence_clamp
from asfm.daemon.model.params import AnticipationParams, ControllerParams, GuardParams
from asfm.daemon.model.response import (
    ARDUCOPTER_RESPONSE,
    LEAD_SLACK_M,
    PX4_RESPONSE,
    ResponseModel,
    delay_steps,
    first_order,
    model_step,
    response_step,
)
from asfm.sim.world import World


def _no_lead(p: ControllerParams) -> ControllerParams:
    return dataclasses.replace(p, anticipation=dataclasses.replace(p.anticipation, lead_gain=0.0))


# The anticipation is off by default (bench/RESULTS.md): these tests turn it on, with the guards
# of the A/B's candidate (slower escape, gentler approach braking).
LEAD = ControllerParams(anticipation=AnticipationParams(response=ARDUCOPTER_RESPONSE, lead_gain=1.0),
                        guards=GuardParams(escape_speed_mps=0.8, approach_brake_mps2=0.8))


def test_batched_response_equals_one_experiment_at_a_time():
    rng = np.random.default_rng(3)
    v, a = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    want = rng.normal(size=(5, 3)) * 2
    vb, ab, _ = response_step(v, a, want, 0.02, ARDUCOPTER_RESPONSE)
    for e in range(5):
        v1, a1, _ = response_step(v[e], a[e], want[e], 0.02, ARDUCOPTER_RESPONSE)
        np.testing.assert_allclose(vb[e], v1, atol=1e-12)
        np.testing.assert_allclose(ab[e], a1, atol=1e-12)


@pytest.mark.parametrize("r", [ARDUCOPTER_RESPONSE, PX4_RESPONSE], ids=["arducopter", "px4"])
def test_response_respects_its_limits_and_dead_time(r):
    dt = 0.02
    m = ResponseModel.at_rest_with(np.zeros(3), r, dt)
    assert m.pending.shape == (delay_steps(r, dt), 3)
    vs, accs = [], []
    for _ in range(400 if r.integral_h_per_s2 == 0 else 2500):  # an integrator settles slowly
        m = model_step(m, np.array([2.0, 0.0, 1.0]), dt, r)
        vs.append(m.vel.copy())
        accs.append(m.acc.copy())
    vs, accs = np.array(vs), np.array(accs)
    n = delay_steps(r, dt)
    assert np.all(vs[:n] == 0.0)  # nothing moves before the dead time is over
    assert vs[n, 0] > 0.0
    assert np.abs(accs[:, 0]).max() <= r.max_accel_h_mps2 + 1e-9
    assert np.abs(np.diff(accs[:, 0])).max() / dt <= r.max_jerk_h_mps3 + 1e-6
    np.testing.assert_allclose(vs[-1], [2.0, 0.0, 1.0], atol=1e-2)  # it gets there, no overshoot
    assert vs[:, 0].max() <= 2.0 + 1e-9
    # the lead: steady-state, an ideal vehicle is (dead time + velocity lag) · v ahead
    assert 0.5 * (r.delay_s + r.tau_s) * 2.0 < m.lead[0] < 2.0 * (r.delay_s + r.tau_s) * 2.0


def test_lead_is_the_gap_between_the_commands_and_the_vehicle_within_its_bound():
    """The world's vehicle and the controller's model are the same response: the lead is how far
    the integral of the commands sent is ahead of the vehicle, as long as it stays within its
    bound (delay + tau) · speed + slack; it never leaves the bound."""
    w = World("promenade", 2, seeds=[1, 2], dt_s=0.02, vehicle=ARDUCOPTER_RESPONSE, controller_params=LEAD)
    r = ARDUCOPTER_RESPONSE
    ideal, clamped, exact = w.drone_pos.copy(), False, 0
    for _ in range(500):
        out = w.step()
        ideal = ideal + out.velocity * 0.02
        m = w.ctrl_state.vehicle
        gap = ideal - w.drone_pos
        lim = (r.delay_s + r.tau_s) * np.maximum(np.linalg.norm(out.velocity[:, :2], axis=-1),
                                                  np.linalg.norm(m.vel[:, :2], axis=-1)) + LEAD_SLACK_M
        assert np.all(np.linalg.norm(m.lead[:, :2], axis=-1) <= lim + 1e-9)
        if not clamped and np.allclose(m.lead, gap, atol=1e-9):
            exact += 1
            continue
        clamped = True  # once the bound has acted, the lead is the bounded one
    assert exact >= 50  # the first second at least: the model's lead is the true gap
    assert np.linalg.norm(gap, axis=-1).max() > 0.3  # the vehicle does lag


def test_a_mismatch_does_not_stay_in_the_lead():
    """Commands the model saw but a real vehicle might have ignored (a take-off it flew on its
    own): once the commands and the model are back at rest, what is left is at most the slack."""
    r, dt = ARDUCOPTER_RESPONSE, 0.02
    m = ResponseModel.at_rest_with(np.zeros(3), r, dt)
    for _ in range(100):
        m = model_step(m, np.array([0.0, 0.0, -0.8]), dt, r)  # 2 s of descent commanded
    assert abs(m.lead[2]) > 0.3
    for _ in range(400):
        m = model_step(m, np.zeros(3), dt, r)
    assert np.linalg.norm(m.lead) <= LEAD_SLACK_M + 1e-9


def test_lead_gain_zero_is_the_step_without_anticipation():
    w = World("promenade", 1, seeds=[4], dt_s=0.02, controller_params=LEAD)
    for _ in range(100):
        w.step()
    scene, state = w.scene(), w.ctrl_state
    assert np.linalg.norm(state.vehicle.lead) > 0.1
    p0 = _no_lead(w.params)
    assert p0.anticipation.lead_s == 0.0
    other = dataclasses.replace(state, vehicle=dataclasses.replace(state.vehicle, lead=np.full((1, 3), 7.0)))
    a, _ = step(scene, state, p0, w.predictor)
    b, _ = step(scene, other, p0, w.predictor)
    np.testing.assert_array_equal(a.velocity, b.velocity)  # gain 0: the lead does not count
    np.testing.assert_array_equal(a.f_total, b.f_total)
    c, _ = step(scene, state, w.params, w.predictor)
    np.testing.assert_allclose(a.companion, c.companion)  # telemetry's point is the point now
    assert not np.allclose(a.f_goal, c.f_goal)  # the lead changes the pull
    assert not np.allclose(a.companion_pred, c.companion_pred)  # and the forecast point


def test_geofence_brakes_from_where_the_vehicle_is_going_to_be():
    g = GuardParams(fence_min=(-5.0, -5.0, 0.3), fence_max=(5.0, 5.0, 4.0))
    pos = np.array([3.0, 0.0, 1.8])
    cmd = np.array([2.0, 0.0, 0.0])
    now, _, _ = geofence_clamp(pos, cmd, g)
    ahead, clamped, outside = geofence_clamp(pos, cmd, g, pos + np.array([1.2, 0.0, 0.0]))
    assert now[0] == pytest.approx(2.0)  # 1.7 m of room: not limited yet
    assert ahead[0] < now[0] and clamped and not outside  # 0.5 m of room ahead: braking


def test_the_fence_never_brakes_from_behind_the_vehicle():
    # Braking, the lead points back along the path while the vehicle itself goes on: the
    # distance to the wall is taken from the vehicle then, not from the point behind it.
    g = GuardParams(fence_min=(-5.0, -5.0, 0.3), fence_max=(5.0, 5.0, 4.0))
    pos, cmd = np.array([4.5, 0.0, 1.8]), np.array([1.5, 0.0, 0.0])
    now, _, _ = geofence_clamp(pos, cmd, g)
    behind, _, _ = geofence_clamp(pos, cmd, g, pos - np.array([1.0, 0.0, 0.0]))
    assert now[0] == pytest.approx(behind[0]) and now[0] < 1.0


def test_a_drone_given_way_towards_a_wall_stays_inside_the_fence():
    """Seed 3000014 at 0.21 pedestrians/m² in the sweep's scene, slower guards and the lead on:
    giving way sent the drone at 2 m/s towards the wall, and the jerk-limited ArduCopter response
    (5 m/s³) carried it out at t = 13.2 s while the fence braked for a first-order lag only, from
    a point behind the vehicle."""
    from asfm.sim.scenario import load_scenario
    from asfm.sim.sweep import BatchSpec, run_batch

    base = ControllerParams(dt_s=0.05)
    p = dataclasses.replace(base, guards=dataclasses.replace(base.guards, escape_speed_mps=0.8,
                                                             approach_brake_mps2=0.8),
                            anticipation=dataclasses.replace(base.anticipation, lead_gain=1.0))
    rows = run_batch(BatchSpec("asfm_pred", 0.21, (3000014,), load_scenario("sweep"), 16.0, 0.05, p))
    assert rows[0]["geofence_exits"] == 0


@pytest.mark.slow
def test_anticipation_follows_a_lagging_vehicle_closer():
    """The promenade on the ArduCopter response, 4 seeds, 40 s: companion error with and without
    the lead (8 seeds, 60 s, in bench/RESULTS.md: the median and the p90 fall; on these 4 seeds
    only the median is clearly lower)."""
    seeds = [0, 1, 2, 3]

    def errors(p):
        w = World("promenade", len(seeds), seeds=seeds, dt_s=0.02, controller_params=p,
                  vehicle=ARDUCOPTER_RESPONSE)
        e = []
        for i in range(2000):
            w.step()
            if i >= 400:
                e.append(np.linalg.norm(w.drone_pos - w.companion_point(), axis=-1))
        return np.array(e)

    with_lead = errors(LEAD)
    without = errors(_no_lead(LEAD))
    assert np.median(with_lead) < 0.9 * np.median(without)


def test_config_names_the_vehicle_preset_or_takes_a_table():
    assert load_config(None, {"model": {"anticipation": {"response": "px4"}}}).model.anticipation.response \
        == PX4_RESPONSE
    table = {"delay_s": 0.2, "tau_s": 0.4, "max_accel_h_mps2": 2.0, "max_jerk_h_mps3": 4.0}
    got = load_config(None, {"model": {"anticipation": {"response": table}}}).model.anticipation.response
    assert got.delay_s == 0.2 and got.tau_s == 0.4
    for bad, words in [({"response": "betaflight"}, "model.anticipation.response: unknown preset"),
                       ({"response": {"delay_s": 5.0}},
                        r"model.anticipation.response.delay_s: must be in \[0, 2\] s, got 5.0"),
                       ({"lead_gain": 1.5}, r"model.anticipation.lead_gain: must be in \[0, 1\], got 1.5")]:
        with pytest.raises(ConfigError, match=words):
            load_config(None, {"model": {"anticipation": bad}})


def test_first_order_has_no_dead_time_or_jerk_limit():
    r = first_order(0.1, 100.0)
    assert r.delay_s == 0.0 and np.isinf(r.max_jerk_h_mps3)
    v, _, _ = response_step(np.zeros(3), np.zeros(3), np.array([1.0, 0, 0]), 0.02, r)
    assert v[0] == pytest.approx(0.2)  # (1/τ)·Δv·dt, no ramp-up


def test_fence_stopping_speed_allows_for_the_vehicle_lag():
    from asfm.daemon.model.guards import _stopping_speed

    room = np.array([0.0, 0.5, 2.0, 8.0])
    for T in (0.0, 0.65):
        v = _stopping_speed(room, 2.0, T)
        np.testing.assert_allclose(v * T + v**2 / (2 * 2.0), room, atol=1e-12)  # stops in the room
    assert np.all(_stopping_speed(room[1:], 2.0, 0.65) < _stopping_speed(room[1:], 2.0, 0.0))
    # the controller uses the vehicle's lag the lead does not cover: the fence brakes earlier
    g = GuardParams(fence_min=(-5.0, -5.0, 0.3), fence_max=(5.0, 5.0, 4.0))
    pos, cmd = np.array([3.0, 0.0, 1.8]), np.array([2.0, 0.0, 0.0])
    ideal, _, _ = geofence_clamp(pos, cmd, g)
    lagging, clamped, _ = geofence_clamp(pos, cmd, g, reaction_s=0.65)
    assert lagging[0] < ideal[0] and clamped


def test_feedforward_takes_the_modelled_integral_back_out():
    """accel_ff = g_d k_d v − g_i K_i I: what the model's velocity loop still holds from the last
    transient is taken back out, so the autopilot flies no slow integral mode off it."""
    from asfm.daemon.model.params import AnticipationParams
    from asfm.daemon.model.response import PX4_RESPONSE

    v = np.array([[1.0, -2.0, 0.5]])
    integral = np.array([[0.5, 0.25]])
    an = AnticipationParams(response=PX4_RESPONSE)
    k_d, k_i = PX4_RESPONSE.drag_h_per_s, PX4_RESPONSE.integral_h_per_s2
    np.testing.assert_allclose(an.accel_ff(v, integral),
                               [[k_d * 1.0 - k_i * 0.5, -2.0 * k_d - k_i * 0.25, 0.0]])
    plain = AnticipationParams(response=PX4_RESPONSE, integral_compensation_gain=0.0)
    np.testing.assert_allclose(plain.accel_ff(v, integral), [[k_d, -2.0 * k_d, 0.0]])
    np.testing.assert_allclose(an.accel_ff(v), plain.accel_ff(v))  # no integral yet
    assert AnticipationParams().accel_ff(v, integral) is None  # ArduCopter: nothing sent


def test_with_the_integral_compensated_the_model_flies_as_a_proportional_loop():
    """Compensating the modelled integral exactly leaves K_v e against an exactly cancelled drag:
    the PX4 model then follows a step as its proportional loop without drag does."""
    import dataclasses

    from asfm.daemon.model.params import AnticipationParams
    from asfm.daemon.model.response import PX4_RESPONSE

    dt = 0.02
    an = AnticipationParams(response=PX4_RESPONSE)
    p_only = dataclasses.replace(PX4_RESPONSE, integral_h_per_s2=0.0, drag_h_per_s=0.0)
    m = ResponseModel.at_rest_with(np.zeros(3), PX4_RESPONSE, dt)
    ref = ResponseModel.at_rest_with(np.zeros(3), p_only, dt)
    cmd = np.array([2.0, 0.0, 0.0])
    for _ in range(300):
        m = model_step(m, cmd, dt, PX4_RESPONSE, an.accel_ff(cmd, m.integral))
        ref = model_step(ref, cmd, dt, p_only)
    # the compensation uses the integral a step before the model's own update: close, not exact
    np.testing.assert_allclose(m.vel, ref.vel, atol=0.02)

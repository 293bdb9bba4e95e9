"""Synthetic recordings for validating the recordings fit: flights of known parameters in the
batched world, written as ``asfm record`` writes them."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np

from asfm.daemon.model.params import ControllerParams
from asfm.schemas import defaults


def simulate_recordings(out_dir: str | Path, params: ControllerParams, *, scenario="sweep",
                        density: float = 0.21, experiments: int = 2, duration_s: float = 60.0,
                        dt_s: float = 0.02, vehicle_tau_s: float = 0.2, vehicle_delay_s: float = 0.0,
                        vehicle=None, noise_m: float = 0.002, anticipation: bool = False,
                        daemon_shaping: bool = False, seed: int = 0, site: str = defaults.SITE,
                        drone: str = defaults.DRONE,
                        predictor=None) -> list[Path]:
    """Fly ``experiments`` drones with ``params`` in the batched world (the daemon's controller
    step; the world's vehicle a first-order lag of time constant ``vehicle_tau_s`` after a dead
    time ``vehicle_delay_s``, or the response ``vehicle`` given) and write one MCAP file each, as
    ``asfm record`` would: the site's mocap frames (every body with Gaussian noise ``noise_m``
    per axis, the obstacles with their shapes) and the drone's telemetry (FOLLOW, companion
    points, the command before and after shaping, the guards that acted). ``anticipation``
    False flies the plain ASFM (the controller's lead on its own vehicle off), the model the
    recordings fit explains the motion with. ``daemon_shaping`` False also lifts the command's
    acceleration and jerk limits, the approach envelopes and the floor's early reaction (the
    drone is the ASFM, as in the thesis's model; the speed limits, the separation floor at its
    distance and the geofence stay, reported in the telemetry); True flies the daemon's shaping
    as configured in ``params``."""
    from asfm.daemon.model.response import VehicleResponse
    from asfm.drivers.mcap_io import McapRecorder
    from asfm.schemas import Body, Keys, MocapFrame, Setpoint, Telemetry

    from ..feed import obstacle_bodies
    from ..scenario import Scenario, load_scenario
    from ..world import World

    scn = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    scn = scn.with_density(density)
    seeds = [seed * 1000 + i for i in range(experiments)]
    inf = math.inf
    kw: dict[str, Any] = {"vehicle": vehicle or VehicleResponse(
        delay_s=vehicle_delay_s, tau_s=vehicle_tau_s, max_accel_h_mps2=inf, max_jerk_h_mps3=inf,
        tau_z_s=vehicle_tau_s, max_accel_z_mps2=inf, max_jerk_z_mps3=inf)}
    if not daemon_shaping:
        params = dataclasses.replace(
            params,
            shaping=dataclasses.replace(params.shaping, max_accel_mps2=math.inf, max_jerk_mps3=math.inf),
            guards=dataclasses.replace(params.guards, approach_brake_mps2=1e6, approach_hard_brake_mps2=0.0,
                                       stranger_speed_mps=0.0,
                                       approach_buffer_m=0.0, floor_reaction_m=0.0, give_way_gain=0.0))
    if not anticipation and hasattr(params, "anticipation"):
        params = dataclasses.replace(
            params, anticipation=dataclasses.replace(params.anticipation, lead_gain=0.0))
    world = World(scn, experiments=experiments, seeds=seeds, dt_s=dt_s, method="asfm_pred",
                  controller_params=params, predictor=predictor, **kw)
    keys = Keys(site=site, drone=drone)
    rng = np.random.default_rng(seed + 12345)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / f"synthetic-{seed}-{i}.mcap" for i in range(experiments)]
    recs = [McapRecorder(p, flush_s=1e9) for p in paths]
    obst = obstacle_bodies(scn)
    t0_ns = 1_700_000_000 * 10**9
    try:
        for n in range(int(round(duration_s / dt_s))):
            t = world.t
            dpos = world.drone_pos + rng.normal(0.0, noise_m, world.drone_pos.shape)
            hpos = world.human_pos + rng.normal(0.0, noise_m, world.human_pos.shape)
            ppos = world.ped_pos + rng.normal(0.0, noise_m, world.ped_pos.shape)
            out_step = world.step()
            for e, rec in enumerate(recs):
                hxy = (float(hpos[e, 0]), float(hpos[e, 1]), 1.7)
                bodies = [Body(name="human", kind="human", position=hxy),
                          Body(name=drone, kind="drone", position=tuple(float(v) for v in dpos[e]))]
                bodies += [Body(name=f"ped{j}", kind="pedestrian", position=(float(p[0]), float(p[1]), 1.7))
                           for j, p in enumerate(ppos[e]) if world.ped_mask[e, j]]
                bodies += obst
                stamp_ns = t0_ns + int(round(t * 1e9))
                rec.write(keys.mocap_for("sim"), MocapFrame(seq=n, stamp_s=t, source="sim", bodies=bodies),
                          log_time_ns=stamp_ns, publish_time_ns=int(round(t * 1e9)))
                o = out_step
                flags = (("approach", o.approach_limited[e]), ("separation_floor", o.floor_active[e]),
                         ("geofence", o.fence_clamped[e] or o.fence_outside[e]))
                guards = [g for g, on in flags if on]
                tel = Telemetry(seq=n, stamp_s=t, state="FOLLOW", frame_seq=n,
                                setpoint_raw=tuple(float(v) for v in o.raw_velocity[e]),
                                setpoint=Setpoint(velocity=tuple(float(v) for v in o.velocity[e])),
                                companion_point=tuple(float(v) for v in o.companion[e]),
                                companion_point_pred=tuple(float(v) for v in o.companion_pred[e]),
                                guards=guards)
                rec.write(keys.telemetry, tel, log_time_ns=stamp_ns + 1000,
                          publish_time_ns=int(round(t * 1e9)))
    finally:
        for rec in recs:
            rec.close()
    return paths

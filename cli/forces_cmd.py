"""``asfm forces``: the ASFM forces on a drone in a small example scene (no I/O, no network)."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("forces", help="print the ASFM force components for an example scene",
                       description="One controller step of the daemon's own code on a small scene (ENU, "
                       "metres): each force component, the companion point and the first velocity command.",
                       epilog="""examples:
  asfm forces
  asfm forces --drone 0 2 1.5 --pedestrian 1 1 --pedestrian -1 2
""")
    p.add_argument("--drone", type=float, nargs=3, default=[0.5, 1.0, 1.5], metavar=("X", "Y", "Z"),
                   help="drone position [m]")
    p.add_argument("--human", type=float, nargs=3, default=[0.0, 0.0, 0.0], metavar=("X", "Y", "Z"),
                   help="accompanied human's position [m]")
    p.add_argument("--human-velocity", type=float, nargs=2, default=[1.0, 0.0], metavar=("VX", "VY"),
                   help="the human's walking velocity [m/s]")
    p.add_argument("--pedestrian", type=float, nargs=2, action="append", default=None, metavar=("X", "Y"),
                   help="another person's floor position (repeatable; default one at 2, 1.5)")
    p.set_defaults(func=_forces)


def _forces(args) -> int:
    import numpy as np

    from asfm.daemon.controller import ControllerState, Scene, empty_scene_arrays, step
    from asfm.daemon.model.params import ControllerParams
    from asfm.daemon.model.predictor import load_predictor

    params = ControllerParams()
    pred = load_predictor()
    hv = np.array([*args.human_velocity, 0.0])
    human = np.array(args.human, dtype=float)
    hist = human[:2] - hv[:2] * pred.dt_s * np.arange(pred.n_history - 1, -1, -1)[:, None]
    peds = args.pedestrian if args.pedestrian is not None else [[2.0, 1.5]]
    extra = empty_scene_arrays()
    extra["people_pos"] = np.array([[x, y, 0.0] for x, y in peds]).reshape(-1, 3)
    extra["people_mask"] = np.ones(len(peds), dtype=bool)
    scene = Scene(np.array(args.drone, dtype=float), np.zeros(3), human, hv, hist, **extra)
    out, _ = step(scene, ControllerState.initial(scene, params), params, pred)
    rows = [("goal (now)", out.f_goal), ("goal (predicted)", out.f_goal_pred), ("people", out.f_people),
            ("obstacles", out.f_obstacles), ("height", out.f_height), ("total", out.f_total)]
    print(f"drone at {args.drone}, human at {args.human} walking {args.human_velocity} m/s, "
          f"{len(peds)} pedestrian(s); weights α={params.alpha} β={params.beta} γ={params.gamma} "
          f"δ={params.delta}")
    print(f"companion point now {np.round(out.companion, 3)}, predicted {np.round(out.companion_pred, 3)}")
    print(f"{'force [m/s²]':<18}{'x':>9}{'y':>9}{'z':>9}")
    for name, f in rows:
        print(f"{name:<18}{f[0]:9.3f}{f[1]:9.3f}{f[2]:9.3f}")
    print(f"first velocity command {np.round(out.velocity, 3)} m/s (after shaping and guards)")
    return 0

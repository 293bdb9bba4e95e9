"""Several drones on one site, without Zenoh: the [drones] config, the tracker's other drones
(mocap tracks, their telemetry, sharing, the silent-telemetry margin, a drone that vanishes in
flight, drones no daemon of the site flies) and the per-pair margin in the model
(``Scene.drones_margin_m``). The daemons themselves: tests/test_multi_drone_runtime.py."""

from __future__ import annotations

import dataclasses
import logging
import math

import msgspec
import numpy as np
import pytest

from asfm.daemon.config import ConfigError, load_config
from asfm.daemon.controller import ControllerState, hold_step, step
from asfm.daemon.model.params import ControllerParams
from asfm.daemon.model.scene import Scene
from asfm.daemon.runtime import make_tracker
from asfm.daemon.tracker import Tracker
from asfm.schemas import (
    ADDED_FIELDS,
    Body,
    DaemonStatus,
    MocapFrame,
    Neighbour,
    Setpoint,
    Telemetry,
    decode,
    encode,
)

PARAMS = ControllerParams()
HUMAN = (1.4, 0.0, 0.0)
OWN = (0.0, 0.0, 1.5)
SP = (0.4, -0.2, 0.0)


class _Predictor:
    """What the tracker asks of a predictor: its step and history length."""

    dt_s = 0.4
    n_history = 2


def _tracker(**kw) -> Tracker:
    kw = {"site_drones": ("bravo", "alpha"), "own_drone": "alpha", "drone_name": "alpha",
          "telemetry_timeout_s": 0.3, "margin_rate_mps": 1.0, "margin_max_m": 1.0, "vanished_hold_s": 2.0,
          **kw}
    return Tracker(**kw)


def _frame(seq: int, t: float, others: dict[str, tuple] | None = None, kind: str = "drone") -> MocapFrame:
    bodies = [Body(name="human", kind="human", position=HUMAN),
              Body(name="alpha", kind="drone", position=OWN)]
    bodies += [Body(name=n, kind=kind, position=p) for n, p in (others or {}).items()]
    return MocapFrame(seq=seq, stamp_s=t, source="test", bodies=bodies)


def _tel(seq: int, state: str = "FOLLOW", velocity=SP, source: str = "bravo",
         guards=("drone_limit",)) -> Telemetry:
    """bravo's telemetry; by default braking for a drone (a drone guard on), so it shares."""
    return Telemetry(seq=seq, state=state, setpoint=None if velocity is None else Setpoint(velocity=velocity),
                     source=source, guards=list(guards))


def _report(tr: Tracker, name: str):
    return next(n for n in tr.neighbour_report if n.name == name)


# ====================================================================== config and ranks


def test_ranks_from_the_sorted_site_names_are_the_same_on_every_daemon():
    """Each daemon of a three-drone site, built from its own config as `asfm run` builds it,
    ranks every drone by its index in the sorted names: what one daemon calls its own rank is
    what every other daemon calls that drone's, in the scene and in the report."""
    names = ["charlie", "alpha", "bravo"]
    where = {"alpha": (0.0, 0.0, 1.5), "bravo": (3.0, 0.0, 1.5), "charlie": (0.0, 3.0, 1.5)}
    own, seen = {}, {}
    for me in names:
        cfg = load_config(None, {"drone": me, "bodies": {"drone": me}, "drones": {"names": names}})
        tr = make_tracker(cfg, _Predictor())
        bodies = [Body(name="human", kind="human", position=HUMAN)]
        bodies += [Body(name=n, kind="drone", position=p) for n, p in where.items()]
        assert tr.ingest(MocapFrame(seq=1, stamp_s=1.0, source="test", bodies=bodies), 1.0)
        scene = tr.scene(1.0)
        others = [n for n in sorted(names) if n != me]  # the scene's order: by name
        assert [n.name for n in tr.neighbour_report] == others
        own[me] = int(scene.own_rank)
        seen[me] = dict(zip(others, scene.drones_rank.astype(int).tolist(), strict=True))
        assert seen[me] == {n.name: n.rank for n in tr.neighbour_report}
        np.testing.assert_array_equal(scene.drones_pos, [where[n] for n in others])
    assert own == {"alpha": 0, "bravo": 1, "charlie": 2}
    for me in names:
        for other, rank in seen[me].items():
            assert rank == own[other], (me, other)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ({"drone": "alpha", "drones": {"names": ["alpha", "bravo", "alpha"]}},
         "drones.names[2]: drone 'alpha' is listed twice"),
        ({"drone": "alpha", "drones": {"names": ["bravo", "charlie"]}},
         "drones.names: this drone 'alpha' (`drone`) is not in the list (bravo, charlie)"),
        ({"drone": "alpha", "drones": {"names": ["alpha", "b/c"]}}, "drones.names[1]: drone 'b/c' must be"),
        ({"drone": "alpha", "drones": {"names": ["alpha", "bravo"], "bodies": {"zulu": "z"}}},
         "drones.bodies.zulu: 'zulu' is not in drones.names (alpha, bravo)"),
        ({"drone": "alpha", "drones": {"names": ["alpha", "bravo"], "bodies": {"bravo": 7}}},
         "drones.bodies.bravo: expected a string, got 7"),
        ({"drone": "alpha",
          "drones": {"names": ["alpha", "bravo", "charlie"], "bodies": {"bravo": "charlie"}}},
         "drones.bodies.charlie: drones 'bravo' and 'charlie' both have the mocap body 'charlie'"),
        ({"drone": "alpha", "drones": {"names": ["alpha", "bravo"], "bodies": {"bravo": "human"}}},
         "drones.bodies.bravo: body 'human' of drone 'bravo' is the accompanied human's (bodies.human)"),
        ({"drone": "alpha", "bodies": {"drone": "rb1"}, "drones": {"names": ["alpha", "rb1"]}},
         "drones.bodies.rb1: body 'rb1' of drone 'rb1' is this drone's (bodies.drone)"),
        ({"drone": "alpha", "bodies": {"drone": "rb1"},
          "drones": {"names": ["alpha"], "bodies": {"alpha": "x"}}},
         "drones.bodies.alpha: 'x' is this drone, whose body is bodies.drone ('rb1')"),
        ({"drones": {"telemetry_timeout_s": 0}}, "drones.telemetry_timeout_s: must be in (0, 10] s, got 0"),
        ({"drones": {"margin_max_m": -1}}, "drones.margin_max_m: must be in [0, 10] m, got -1"),
        ({"drones": {"vanished_hold_s": 0}}, "drones.vanished_hold_s: must be in (0, 600] s, got 0"),
    ],
)
def test_bad_drones_config_is_refused_naming_the_key(override, message):
    with pytest.raises(ConfigError) as exc:
        load_config(overrides=override)
    assert str(exc.value).startswith(message), str(exc.value)
    assert "\n" not in str(exc.value)


def test_asfm_run_refuses_a_bad_drones_list_in_one_line(tmp_path, capsys):
    from asfm.cli.main import main

    cfg = tmp_path / "c.toml"
    cfg.write_text('drone = "alpha"\n[bodies]\ndrone = "alpha"\n'
                   '[drones]\nnames = ["bravo", "alpha", "bravo"]\n')
    assert main(["run", "--config", str(cfg)]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and "drones.names[2]: drone 'bravo' is listed twice" in err[0], err


def test_the_drones_keys_load_and_name_the_bodies():
    cfg = load_config(None, {"drone": "alpha", "bodies": {"drone": "alpha"},
                             "drones": {"names": ["bravo", "alpha"], "bodies": {"bravo": "bravo_rb"}}})
    assert cfg.drones.body_of("bravo") == "bravo_rb" and cfg.drones.ranks() == {"alpha": 0, "bravo": 1}
    assert load_config().drones.names == []  # alone by default


# ====================================================================== the tracker


def test_a_neighbour_is_a_tracked_body_never_a_person_with_its_velocity():
    """bravo flies at 0.5 m/s east, its body labelled a pedestrian by a body map's mistake: it is
    in the scene as a drone, with the tracker's velocity estimate, and not among the people."""
    tr = _tracker(drone_bodies={"bravo": "bravo_rb"})
    t = 1.0
    for i in range(100):
        t = 1.0 + i * 0.01
        p = (2.0 + 0.5 * (t - 1.0), 1.0, 1.5)
        assert tr.ingest(_frame(i + 1, t, {"bravo_rb": p}, kind="pedestrian"), t)
    s = tr.scene(t)
    assert s.people_pos.shape == (0, 3)
    np.testing.assert_allclose(s.drones_pos, [p])
    np.testing.assert_allclose(s.drones_vel, [[0.5, 0.0, 0.0]], atol=0.02)
    assert s.drones_mask.tolist() == [True] and s.drones_sharing.tolist() == [False]
    n = _report(tr, "bravo")
    assert n.present and n.rank == 1 and math.isclose(n.distance_m, math.dist(p, OWN))
    assert tr.nearest_drone_m() == n.distance_m


def test_sharing_while_the_telemetry_is_fresh_then_a_margin_that_grows_with_its_silence():
    """Fresh telemetry with a setpoint: bravo shares, its setpoint is the scene's and no margin.
    Silent: bravo's measured velocity is used (not sharing) and the pair's separation grows by
    margin_rate · age up to margin_max. Back: sharing again. On the ground: no margin. A message
    without a setpoint (its daemon commands nothing): not sharing."""
    tr = _tracker()
    seq = 0

    def at(t: float, z: float = 1.5):
        nonlocal seq
        seq += 1
        assert tr.ingest(_frame(seq, t, {"bravo": (3.0, 0.0, z)}), t)
        return tr.scene(t)

    assert tr.neighbour_telemetry("bravo", _tel(1), 1.0)
    s = at(1.1)
    assert s.drones_sharing.tolist() == [True] and s.drones_margin_m.tolist() == [0.0]
    np.testing.assert_array_equal(s.drones_setpoint, [SP])
    assert _report(tr, "bravo").sharing and _report(tr, "bravo").state == "FOLLOW"
    margins = []
    for t in (1.25, 1.5, 1.8, 2.5, 4.0):  # silent from 1.0 s
        s = at(t)
        share = t - 1.0 <= tr.telemetry_timeout_s
        assert s.drones_sharing.tolist() == [share]
        assert s.drones_margin_m[0] == (0.0 if share else pytest.approx(min(1.0, 1.0 * (t - 1.0))))
        margins.append(float(s.drones_margin_m[0]))
    assert margins == sorted(margins) and margins[-1] == 1.0 and 0.0 < margins[1] < 1.0
    assert tr.neighbour_telemetry("bravo", _tel(2), 4.0)
    s = at(4.05)
    assert s.drones_sharing.tolist() == [True] and s.drones_margin_m.tolist() == [0.0]
    assert tr.neighbour_telemetry("bravo", _tel(3, state="LANDED", velocity=None), 6.0)
    s = at(6.0, z=0.05)  # landed: its daemon commands nothing, and it stands on the ground
    assert s.drones_sharing.tolist() == [False] and s.drones_margin_m.tolist() == [0.0]
    assert tr.neighbour_telemetry("bravo", _tel(4, state="HOLD", velocity=None), 6.1)
    s = at(6.1)  # its daemon says HOLD yet sends nothing: it flies, and its last setpoint is 2.1 s old
    assert s.drones_sharing.tolist() == [False] and s.drones_margin_m[0] == pytest.approx(1.0)
    assert _report(tr, "bravo").state == "HOLD"


def test_a_neighbour_held_by_its_person_floor_does_not_share():
    """Its telemetry says the person floor held its command (guards: separation_floor): it is not
    taking its half of the pair's correction, so this drone takes the whole; the next message
    without it: sharing again."""
    tr = _tracker()
    held = Telemetry(seq=1, state="FOLLOW", setpoint=Setpoint(velocity=SP),
                     guards=["separation_floor", "drone_limit"], source="bravo")
    assert tr.neighbour_telemetry("bravo", held, 1.0)
    assert tr.ingest(_frame(1, 1.05, {"bravo": (3.0, 0.0, 1.5)}), 1.05)
    s = tr.scene(1.05)
    assert s.drones_sharing.tolist() == [False] and not _report(tr, "bravo").sharing
    assert tr.neighbour_telemetry("bravo", _tel(2), 1.1)
    assert tr.ingest(_frame(2, 1.15, {"bravo": (3.0, 0.0, 1.5)}), 1.15)
    assert tr.scene(1.15).drones_sharing.tolist() == [True]


def test_a_neighbour_braking_for_no_drone_does_not_share():
    """Its telemetry lists no drone guard: whatever this drone's view of the pair, it is not
    braking for it, so this drone takes the whole correction; braking (drone_limit or
    drone_escape) again: sharing."""
    tr = _tracker()
    for seq, guards, share in ((1, (), False), (2, ("approach",), False), (3, ("drone_limit",), True),
                               (4, ("drone_escape",), True), (5, (), False)):
        t = seq * 0.1
        assert tr.neighbour_telemetry("bravo", _tel(seq, guards=guards), t)
        assert tr.ingest(_frame(seq, t + 0.01, {"bravo": (3.0, 0.0, 1.5)}), t + 0.01)
        assert tr.scene(t + 0.01).drones_sharing.tolist() == [share], guards
        assert _report(tr, "bravo").sharing is share


def test_a_neighbour_that_vanishes_while_flying_is_held_where_it_was_then_dropped(caplog):
    """In the air (its telemetry says FOLLOW): gone from the mocap, it is held at its last pose at
    rest for vanished_hold_s after it was last seen, with a margin growing with the pose's age,
    counted and logged once; then absent. Back in the mocap: tracked again. On the ground with a
    daemon that does not fly it: absent at once, nothing reported."""
    tr = _tracker()
    with caplog.at_level(logging.INFO, logger="asfm.daemon.tracker"):
        for i in range(30):
            t = 1.0 + 0.01 * i
            tr.ingest(_frame(i + 1, t, {"bravo": (3.0 + 0.5 * (t - 1.0), 0.0, 1.5)}), t)
            tr.neighbour_telemetry("bravo", _tel(i + 1), t)
        last = tr.position_of("bravo").copy()
        seq, t = 30, 1.29
        for dt in (0.2, 0.5, 1.0, 1.9):  # only alpha and the human in the frames from now on
            seq += 1
            tr.ingest(_frame(seq, t + dt), t + dt)
            tr.neighbour_telemetry("bravo", _tel(seq), t + dt)
            s = tr.scene(t + dt)
            n = _report(tr, "bravo")
            assert s.drones_mask.tolist() == [True] and n.present
            assert n.vanished == (dt > tr.drone_timeout_s)
            if n.vanished:  # held: its last pose, at rest, not sharing, a margin for its pose's age
                np.testing.assert_array_equal(s.drones_pos, [last])
                np.testing.assert_array_equal(s.drones_vel, [[0.0, 0.0, 0.0]])
                assert s.drones_sharing.tolist() == [False]
                assert s.drones_margin_m[0] == pytest.approx(min(1.0, dt))
        seq += 1
        tr.ingest(_frame(seq, t + 2.1), t + 2.1)
        s = tr.scene(t + 2.1)  # past vanished_hold_s since it was last seen
        assert s.drones_mask.tolist() == [False] and not _report(tr, "bravo").vanished
        seq += 1
        tr.ingest(_frame(seq, t + 2.2, {"bravo": (1.0, 1.0, 1.2)}), t + 2.2)
        assert tr.scene(t + 2.2).drones_mask.tolist() == [True] and not _report(tr, "bravo").vanished
    gone = [r.getMessage() for r in caplog.records if "gone from the mocap" in r.getMessage()]
    assert len(gone) == 1 and "drone 'bravo'" in gone[0] and tr.counters.neighbour_vanished == 1

    tr = _tracker()  # on the ground, its daemon IDLE: not flying
    tr.ingest(_frame(1, 1.0, {"bravo": (3.0, 0.0, 0.0)}), 1.0)
    tr.neighbour_telemetry("bravo", _tel(1, state="IDLE", velocity=None), 1.0)
    tr.ingest(_frame(2, 1.5), 1.5)
    assert tr.scene(1.5).drones_mask.tolist() == [False] and tr.counters.neighbour_vanished == 0


def test_bad_old_and_foreign_telemetry_is_counted_logged_once_per_cause_and_never_used(caplog):
    tr = _tracker()
    with caplog.at_level(logging.WARNING, logger="asfm.daemon.tracker"):
        assert tr.neighbour_telemetry("bravo", _tel(5), 1.0)
        for k in range(3):  # a daemon flying 'charlie' on this site, not in the list
            assert not tr.neighbour_telemetry("charlie", _tel(k), 1.0 + k * 0.01)
        assert not tr.neighbour_telemetry("alpha", _tel(1), 1.0)  # its own: not counted
        assert not tr.neighbour_telemetry("bravo", _tel(6, velocity=(math.nan, 0.0, 0.0)), 1.05)
        assert not tr.neighbour_telemetry("bravo", _tel(7, velocity=(40.0, 0.0, 0.0)), 1.06)
        assert not tr.neighbour_telemetry("bravo", None, 1.07, "invalid Telemetry: … (at $.state)")
        assert not tr.neighbour_telemetry("bravo", _tel(5), 1.08)  # a repeat
        assert not tr.neighbour_telemetry("bravo", _tel(2), 1.09)  # older
        assert tr.neighbour_telemetry("bravo", _tel(8, velocity=(0.1, 0.0, 0.0)), 1.1)
        assert tr.neighbour_telemetry("bravo", _tel(0), 2.0)  # after a silence: a restarted daemon
    c = tr.counters
    assert (c.neighbour_telemetry, c.neighbour_foreign, c.neighbour_bad, c.neighbour_old) == (3, 3, 3, 2)
    lines = [r.getMessage() for r in caplog.records]
    assert sum("'charlie'" in ln and "not in drones.names" in ln for ln in lines) == 1
    assert sum("sequence" in ln for ln in lines) == 1  # one line for the two (a cause, rate-limited)
    assert sum("non-finite or faster" in ln for ln in lines) == 1
    assert sum("at $.state" in ln for ln in lines) == 1
    tr.ingest(_frame(1, 2.0, {"bravo": (3.0, 0.0, 1.5)}), 2.0)
    np.testing.assert_array_equal(tr.scene(2.0).drones_setpoint, [SP])  # the bad ones never got in


def test_a_drone_body_no_daemon_of_the_site_flies_is_avoided_without_sharing(caplog):
    """A drone-kind body not in drones.names: one more drone of the scene, after the listed
    ones, ranked after them, never sharing, with the full margin while it flies (never heard)."""
    tr = _tracker()
    with caplog.at_level(logging.WARNING, logger="asfm.daemon.tracker"):
        for i in range(3):
            tr.ingest(_frame(i + 1, 1.0 + 0.01 * i, {"zulu": (-2.0, 2.0, 1.0)}), 1.0 + 0.01 * i)
            s = tr.scene(1.0 + 0.01 * i)
    assert [n.name for n in tr.neighbour_report] == ["bravo", "zulu"]
    assert s.drones_mask.tolist() == [False, True] and s.drones_sharing.tolist() == [False, False]
    assert s.drones_margin_m.tolist() == [0.0, 1.0] and s.drones_rank[1] > max(s.drones_rank[0], s.own_rank)
    assert _report(tr, "zulu").rank == -1
    assert sum("'zulu' is a drone not in drones.names" in r.getMessage() for r in caplog.records) == 1


def test_alone_the_scene_has_no_drones_and_unseen_neighbours_change_no_bit():
    """No other drone anywhere: drones_pos None, the single-drone scene. Neighbours listed but
    never seen: all masked, and the step and HOLD give the same bits as with none."""
    from asfm.sim.world import default_predictor

    pred = default_predictor()
    hist = dict(history_dt_s=pred.dt_s, history_len=max(pred.n_history, 2))
    alone, listed = Tracker(drone_name="alpha", **hist), _tracker(**hist)
    for tr in (alone, listed):
        for i in range(40):
            tr.ingest(_frame(i + 1, 1.0 + 0.01 * i), 1.0 + 0.01 * i)
    a, b = alone.scene(1.39), listed.scene(1.39)
    assert a.drones_pos is None and alone.neighbour_report == []
    assert b.drones_mask.tolist() == [False]
    sa, sb = ControllerState.initial(a, PARAMS), ControllerState.initial(b, PARAMS)
    for _ in range(3):
        oa, sa = step(a, sa, PARAMS, pred)
        ob, sb = step(b, sb, PARAMS, pred)
        for f in dataclasses.fields(oa):
            x, y = getattr(oa, f.name), getattr(ob, f.name)
            if x is not None and y is not None:
                assert np.asarray(x).tobytes() == np.asarray(y).tobytes(), f.name
    assert hold_step(a, sa, PARAMS)[0].velocity.tobytes() == hold_step(b, sb, PARAMS)[0].velocity.tobytes()


# ====================================================================== the model's per-pair margin


def _pair_scene(margin) -> Scene:
    """This drone hovering 1.5 m west of another at its height, neither moving, no people."""
    return Scene(
        drone_pos=np.array([0.0, 0.0, 1.5]), drone_vel=np.zeros(3), human_pos=np.array([-1.2, 0.0, 0.0]),
        human_vel=np.zeros(3), human_history=np.array([[-1.2, 0.0], [-1.2, 0.0]]),
        people_pos=np.zeros((0, 3)), people_mask=np.zeros(0, bool), people_vel=np.zeros((0, 3)),
        cylinders=np.zeros((0, 4)), cylinders_mask=np.zeros(0, bool), boxes=np.zeros((0, 6)),
        boxes_mask=np.zeros(0, bool), drones_pos=np.array([[1.5, 0.0, 1.5]]), drones_vel=np.zeros((1, 3)),
        drones_mask=np.ones(1, bool), drones_setpoint=np.zeros((1, 3)), drones_sharing=np.zeros(1, bool),
        drones_rank=np.ones(1), own_rank=np.zeros(()), drones_margin_m=margin)


def test_the_margin_widens_the_pairs_separation_and_none_is_zero_bit_for_bit():
    """At 1.5 m the 1.0 m separation does not act; a 0.8 m margin makes it 1.8 m: the drone
    escapes straight away from the other. No margin and a zero margin: the same bits."""
    base = _pair_scene(None)
    state = ControllerState.initial(base, PARAMS)
    plain, _ = hold_step(base, state, PARAMS)
    zero, _ = hold_step(_pair_scene(np.zeros(1)), state, PARAMS)
    wide, _ = hold_step(_pair_scene(np.array([0.8])), state, PARAMS)
    for f in dataclasses.fields(plain):
        x, y = getattr(plain, f.name), getattr(zero, f.name)
        if x is not None:
            assert np.asarray(x).tobytes() == np.asarray(y).tobytes(), f.name
    assert not plain.drone_escape and wide.drone_escape
    v = wide.velocity
    assert v[0] < 0 and abs(v[1]) < 1e-9 and abs(v[2]) < 1e-9  # away from it, along −x
    assert float(np.linalg.norm(v)) == pytest.approx(PARAMS.guards.escape_speed_mps)


# ====================================================================== the wire


def _earlier_release(cls):
    """``cls`` as the release before the other drones decoded it: without the added fields,
    unknown fields forbidden."""
    spec = []
    for f in msgspec.structs.fields(cls):
        if f.name in ADDED_FIELDS[cls.__name__]:
            continue
        if f.default is not msgspec.NODEFAULT:
            spec.append((f.name, f.type, f.default))
        elif f.default_factory is not msgspec.NODEFAULT:
            spec.append((f.name, f.type, msgspec.field(default_factory=f.default_factory)))
        else:
            spec.append((f.name, f.type))
    return msgspec.defstruct(cls.__name__, spec, kw_only=True, frozen=True, forbid_unknown_fields=True)


def test_a_daemon_alone_sends_what_the_earlier_release_decodes_and_with_drones_the_new_fields():
    old_tel, old_status = _earlier_release(Telemetry), _earlier_release(DaemonStatus)
    alone = Telemetry(seq=4, state="FOLLOW", guards=["approach"], setpoint=Setpoint(velocity=SP),
                      counters={"ticks": 4})
    data = encode(alone)
    assert msgspec.msgpack.encode(msgspec.msgpack.decode(data, type=old_tel)) == data  # the old bytes
    assert decode(Telemetry, data) == alone
    st = DaemonStatus(site="lab", drone="alpha", state="IDLE")
    assert msgspec.msgpack.decode(encode(st), type=old_status).drone == "alpha"
    flying = msgspec.structs.replace(alone, nearest_drone_m=2.0, guards=["drone_limit"],
                                     drones=[Neighbour(name="bravo", rank=1, present=True, sharing=True)])
    assert decode(Telemetry, encode(flying)) == flying
    with pytest.raises(msgspec.ValidationError, match="unknown field `nearest_drone_m`"):
        msgspec.msgpack.decode(encode(flying), type=old_tel)
    st = msgspec.structs.replace(st, drones=[Neighbour(name="bravo", vanished=True)],
                                 drone_guards=["drone_escape"])
    assert decode(DaemonStatus, encode(st)) == st

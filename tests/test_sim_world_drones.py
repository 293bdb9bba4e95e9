"""``asfm sim world --drones N`` (issue #27): the world's external several-drone step, the humans
sharing one looped route, the mocap feed with N drones and N humans, and the command's options.
One drone stays the one-drone world and feed, bit for bit."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from asfm.cli.common import CliError
from asfm.cli.main import main
from asfm.cli.sim_cmd import drone_plan, mavlink_urls
from asfm.schemas import Keys, MocapFrame, Telemetry, encode
from asfm.schemas.defaults import DRONE, SIM_MAVLINK_URL
from asfm.sim.feed import MocapFeed
from asfm.sim.scenario import load_scenario
from asfm.sim.world import World, check_drones, shared_route_starts

DT = 1.0 / 120.0
FAR = 1e4


def _walk(world: World, steps: int, rows: int, seed: int = 3) -> None:
    """Step an external world with drones that jitter about their posts (a fixed seed)."""
    rng = np.random.default_rng(seed)
    pos = np.array(world.drone_pos, dtype=float).reshape(rows, 3)
    for _ in range(steps):
        pos = pos + rng.normal(0.0, 0.01, pos.shape)
        world.step(DT, drone_pos=pos, drone_vel=np.tile([0.3, 0.1, 0.0], (rows, 1)))


def _state(world: World) -> np.ndarray:
    return np.concatenate([world.crowd.pos.ravel(), world.crowd.vel.ravel(), world.human_heading.ravel()])


# --------------------------------------------------------------------------- the world


@pytest.mark.parametrize("scenario", ["plaza", "sweep", "crossing"])
def test_one_external_drone_is_the_one_drone_world_bit_for_bit(scenario):
    """drones=1 with shared_route (what the several-drone feed builds) steps exactly as the
    one-drone world the feed has always built, a drone given as (3,) or (1, 3) alike."""
    ref = World(scenario, 1, drone="external", dt_s=DT)
    one = World(scenario, 1, drone="external", dt_s=DT, drones=1, shared_route=True)
    assert type(one.crowd) is type(ref.crowd) and one.R == ref.R == 1
    np.testing.assert_array_equal(one.drone_pos, ref.drone_pos)
    _walk(ref, 240, 1)
    _walk(one, 240, 1)
    assert _state(one).tobytes() == _state(ref).tobytes()
    flat = World(scenario, 1, drone="external", dt_s=DT)
    rng = np.random.default_rng(3)
    pos = np.array(flat.drone_pos, dtype=float).reshape(3)
    for _ in range(240):
        pos = pos + rng.normal(0.0, 0.01, 3)
        flat.step(DT, drone_pos=pos, drone_vel=np.array([0.3, 0.1, 0.0]))
    assert _state(flat).tobytes() == _state(ref).tobytes()


def test_several_external_drones_step_with_one_row_per_drone():
    w = World("plaza", 1, drone="external", dt_s=DT, drones=3, shared_route=True)
    assert (w.H, w.F, w.R) == (3, 3, 3)
    assert w.human_pos.shape == (3, 3) and w.drone_pos.shape == (3, 3) and w.drones_pos.shape == (1, 3, 3)
    assert w.human_heading.shape == (3,) and w.others_pos.shape == (3, 2 + w.N, 3)
    # every drone starts on its post, 1.2 m to its human's left at the companion height
    np.testing.assert_allclose(w.companion_point()[:, :2], w.drone_pos[:, :2], atol=1e-12)
    np.testing.assert_allclose(w.drone_pos[0, :2], load_scenario("plaza").drone_start[:2], atol=1e-12)
    assert w.step(DT, drone_pos=w.drone_pos, drone_vel=np.zeros((3, 3))) is None
    w.step(DT, drone_pos=w.drones_pos.copy())  # (E, F, 3) as well, velocity zero
    np.testing.assert_array_equal(w.drone_vel, 0.0)
    for bad in (np.zeros(3), np.zeros((1, 3)), np.zeros((2, 3))):
        with pytest.raises(ValueError, match="3 drones fly"):
            w.step(DT, drone_pos=bad)
    with pytest.raises(ValueError, match="needs drone_pos"):
        w.step(DT)


def test_the_crowd_feels_each_external_drone():
    """A drone next to a person pushes that person (its own human with the companion reaction,
    another drone's human and the pedestrians as the pedestrians react); drones out of reach
    push nobody; the others' positions are as passed."""
    def after(pos) -> World:
        w = World("plaza", 1, drone="external", dt_s=DT, drones=3, shared_route=True)
        w.step(DT, drone_pos=np.asarray(pos, dtype=float))
        return w

    far = np.full((3, 3), FAR)
    base = after(far)
    start = World("plaza", 1, drone="external", dt_s=DT, drones=3, shared_route=True)
    for k in range(3):
        for target in range(3):  # drone k 0.4 m behind-left of human `target`, at 1.8 m
            pos = far.copy()
            pos[k] = start.human_pos[target] + [0.0, 0.4, 1.8]
            w = after(pos)
            np.testing.assert_array_equal(w.drone_pos, pos)
            dv = np.abs(w.crowd.vel[0] - base.crowd.vel[0]).max(axis=-1)
            assert dv[target] > 1e-6, (k, target)
            assert np.all(dv[[a for a in range(3) if a != target]] == 0.0), (k, target)  # the humans apart
    # a pedestrian next to drone 2
    pos = far.copy()
    pos[2] = start.ped_pos[0, 0] + [0.3, 0.0, 1.8]
    dv = np.abs(after(pos).crowd.vel[0] - base.crowd.vel[0]).max(axis=-1)
    assert dv[3] > 1e-6 and np.all(dv[:3] == 0.0)
    # own human and another's human react with different force sets (the companion's vs a pedestrian's)
    own, other = far.copy(), far.copy()
    own[0] = start.human_pos[0] + [0.0, 0.4, 1.8]
    other[1] = start.human_pos[0] + [0.0, 0.4, 1.8]
    assert not np.array_equal(after(own).crowd.vel[0, 0], after(other).crowd.vel[0, 0])


def test_humans_share_a_looped_route_spaced_evenly_along_it():
    scn = load_scenario("plaza")
    wp = np.array(scn.waypoints)
    starts, first = shared_route_starts(wp, 3)
    np.testing.assert_array_equal(starts[0], wp[0])
    assert first[0] == 1
    seg = np.roll(wp, -1, axis=0) - wp
    length = np.hypot(seg[:, 0], seg[:, 1])
    total = length.sum()

    def arc(p, j):  # arc length of a point on the segment ending at waypoint j
        a = (j - 1) % len(wp)
        return length[:a].sum() + math.dist(p, wp[a])

    s = [arc(p, j) for p, j in zip(starts, first, strict=True)]
    np.testing.assert_allclose(np.diff(s), total / 3, atol=1e-9)
    w = World(scn, 1, drone="external", dt_s=DT, drones=3, shared_route=True)
    np.testing.assert_allclose(w.human_pos[:, :2], starts, atol=1e-12)
    assert w.route_idx.tolist() == [first.tolist()]
    np.testing.assert_array_equal(w.route[0, 1], wp)  # every human walks the same loop
    # the route is needed for several drones: refused without shared_route, and unless it loops
    with pytest.raises(ValueError, match="one fixed route"):
        check_drones(scn, 3)
    check_drones(scn, 3, shared_route=True)
    import msgspec

    open_route = msgspec.structs.replace(scn, human=msgspec.structs.replace(scn.human, loop=False))
    with pytest.raises(ValueError, match="does not loop"):
        check_drones(open_route, 2, shared_route=True)
    # random-waypoint and crossing scenarios draw their own routes, as in the sweep
    check_drones(load_scenario("sweep"), 3, shared_route=True)
    sweep = World("sweep", 1, drone="external", dt_s=DT, drones=2, shared_route=True)
    assert not np.array_equal(sweep.route[0, 0], sweep.route[0, 1])


# --------------------------------------------------------------------------- the feed


class FakeVehicle:
    def __init__(self, position) -> None:
        self.position = tuple(float(x) for x in position)

    def true_state(self):
        return SimpleNamespace(position=self.position, velocity=(0.0, 0.0, 0.0),
                               orientation=(0.0, 0.0, 0.0, 1.0))


class FakeSession:
    """Subscriptions only: what the feed declares with wait_for_follow."""

    def __init__(self) -> None:
        self.subs: dict[str, object] = {}

    def declare_subscriber(self, key, cb):
        self.subs[key] = cb
        return SimpleNamespace(undeclare=lambda: None)


def _sample(key: str, state: str):
    data = encode(Telemetry(state=state))
    return SimpleNamespace(key_expr=key, payload=SimpleNamespace(to_bytes=lambda: data))


def _feed(n: int, *, heights=None, session=None, **kw):
    """A feed of ``n`` fake vehicles on their posts (at ``heights``) into a list of frames."""
    scn = load_scenario("plaza")
    frames: list[MocapFrame] = []
    world = World(scn, 1, drone="external", dt_s=DT, drones=n, shared_route=True)
    vehicles = [FakeVehicle((*p[:2], h)) for p, h in zip(world.drone_pos, heights or [0.0] * n, strict=True)]
    names = [f"d{k}" for k in range(n)]
    feed = MocapFeed(scn, session, Keys("lab", names[0]), vehicles, noise_m=0.0, drone_name=names,
                     human_name=[f"h{k}" for k in range(n)], sink=frames.append, world=world, **kw)
    return feed, vehicles, frames


def test_the_feed_publishes_every_drone_and_every_human():
    feed, vehicles, frames = _feed(3)
    feed.tick(DT)
    (frame,) = frames
    by_kind: dict[str, list[str]] = {}
    for b in frame.bodies:
        by_kind.setdefault(b.kind, []).append(b.name)
    assert by_kind["human"] == ["h0", "h1", "h2"] and by_kind["drone"] == ["d0", "d1", "d2"]
    assert len(by_kind["pedestrian"]) == load_scenario("plaza").pedestrians
    assert by_kind["obstacle"] == ["obstacle0", "obstacle1", "obstacle2", "box0"]  # with their shapes
    assert frame.source == "sim" and frame.seq == 1 and frame.stamp_s > 0
    pos = {b.name: b.position for b in frame.bodies}
    for k, v in enumerate(vehicles):
        assert pos[f"d{k}"] == pytest.approx(v.position)
        assert pos[f"h{k}"][:2] == pytest.approx(tuple(feed.world.human_pos[k, :2]))


def test_the_world_waits_for_every_drone_up_and_following():
    feed, vehicles, _ = _feed(3, heights=[1.5, 1.5, 0.2], start_height_m=1.0)
    feed.tick(DT)
    assert not feed.started and feed.world.steps == 0  # one drone still low: everyone waits
    vehicles[2].position = (*vehicles[2].position[:2], 1.2)
    feed.tick(DT)
    assert feed.started and feed.world.steps == 1

    session = FakeSession()
    feed, vehicles, _ = _feed(2, heights=[1.8, 1.8], session=session, wait_for_follow=True)
    assert set(session.subs) == {Keys("lab", "d0").telemetry, Keys("lab", "d1").telemetry}
    session.subs[Keys("lab", "d0").telemetry](_sample(Keys("lab", "d0").telemetry, "FOLLOW"))
    session.subs[Keys("lab", "d1").telemetry](_sample(Keys("lab", "d1").telemetry, "TAKEOFF"))
    feed.tick(DT)
    assert not feed.started  # drone d1 not following yet
    session.subs[Keys("lab", "d1").telemetry](_sample(Keys("lab", "d1").telemetry, "FOLLOW"))
    feed.tick(DT)
    assert feed.started


def test_a_one_vehicle_feed_is_todays_feed():
    """One vehicle (not a list): the one-drone world, names and frames as before — the human
    'human', the drone first after the pedestrians, the noise drawn in the same order."""
    scn = load_scenario("plaza")
    a, b = [], []
    v = FakeVehicle((-4.0, -2.8, 1.8))
    fa = MocapFeed(scn, None, Keys(), v, sink=a.append)
    fb = MocapFeed(scn, None, Keys(), [v], drone_name=[DRONE], human_name=["human"], sink=b.append)
    for _ in range(30):
        fa.tick(DT)
        fb.tick(DT)
    assert fa.world.H == 1 and fa.human_name == "human" and fa.drone_name == DRONE
    assert [(f.seq, f.bodies) for f in a] == [(f.seq, f.bodies) for f in b]
    assert _state(fa.world).tobytes() == _state(fb.world).tobytes()


# --------------------------------------------------------------------------- the command


def _args(**kw):
    base = dict(drones=None, drone_names=None, mavlink_url=None, drone=DRONE, vehicle="sim", mocap="zenoh")
    return SimpleNamespace(**{**base, **kw})


def test_drone_names_humans_and_mavlink_ports():
    assert drone_plan(_args()) is None and drone_plan(_args(drones=1)) is None  # today's world
    names, humans, urls = drone_plan(_args(drones=3))
    assert names == ["drone1", "drone2", "drone3"] and humans == ["human1", "human2", "human3"]
    head, port = SIM_MAVLINK_URL.rsplit(":", 1)
    assert urls == [f"{head}:{int(port) + k}" for k in range(3)]
    names, _, urls = drone_plan(_args(drone_names="alpha,bravo", mavlink_url=["udpout:127.0.0.1:9000",
                                                                             "udpout:127.0.0.1:9100"]))
    assert names == ["alpha", "bravo"] and urls == ["udpout:127.0.0.1:9000", "udpout:127.0.0.1:9100"]
    assert mavlink_urls(["tcpin:127.0.0.1:0"], 2) == ["tcpin:127.0.0.1:0"] * 2  # 0: each a free port
    for kw, words in ((dict(drones=2, mavlink_url=["a:1", "b:2", "c:3"]), "given 3 times"),
                      (dict(drones=2, drone_names="a,b,c"), "3 names for --drones 2"),
                      (dict(drone_names="a,a"), "twice"),
                      (dict(drones=2, drone="x"), "--drone-names"),
                      (dict(drones=2, vehicle="none"), "simulated vehicles only"),
                      (dict(drones=0), ">= 1"),
                      (dict(drones=2, drone_names="a/b,c"), "--drone-names"),
                      (dict(drones=1, mavlink_url=["a:1", "b:2"]), "more than once")):
        with pytest.raises(CliError, match=words):
            drone_plan(_args(**kw))


def test_sim_world_refuses_a_scenario_without_routes_for_the_drones_in_one_line(capsys):
    assert main(["sim", "world", "--scenario", "crossing", "--drones", "5", "--duration", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--drones 5" in err[0] and "1 to 4" in err[0], err


def test_the_natnet_body_map_of_a_world_of_drones_names_each_person_and_drone(tmp_path):
    """``--mocap natnet --drones N``: the bridge's body map lists every accompanied person and every
    drone with its kind, as the world's Zenoh frames carry them."""
    from asfm.drivers.mocap.bodymap import load_body_map
    from asfm.sim.natnet_feed import body_map_toml

    scenario = load_scenario("plaza")
    path = tmp_path / "bodies.toml"
    path.write_text(body_map_toml(scenario, human=["human1", "human2"], drone=["drone1", "drone2"]))
    bodies = load_body_map(path)
    assert [bodies.lookup(n).kind for n in ("human1", "human2", "drone1", "drone2", "ped7")] == [
        "human", "human", "drone", "drone", "pedestrian"]
    world = World(scenario, experiments=1, drone="external", dt_s=0.01, drones=2, shared_route=True)
    assert world.F == 2
    one = body_map_toml(scenario, drone="alpha")  # one drone: as before
    assert '[bodies."human"]' in one and '[bodies."alpha"]' in one and "human1" not in one

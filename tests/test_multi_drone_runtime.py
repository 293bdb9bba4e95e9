"""Several drones on one site, flown: the real daemon in-process with a simulated PX4 on loopback
UDP, and the other drones as a fake neighbour (its mocap body and its telemetry, published by
this test) or as a second real daemon.

What is asserted is what the daemons did (their scenes, telemetry, status, counters and log
lines), never how fast the machine was: every wait has a generous deadline.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import socket
import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np
import pytest
import zenoh
from daemon_rig import DaemonRig, free_port, run

from asfm.cli.common import query_status
from asfm.cli.main import main
from asfm.daemon.config import load_config
from asfm.daemon.runtime import Daemon
from asfm.drivers.zenoh_io import MocapPublisher, make_config, open_session
from asfm.schemas import Body, Keys, MocapFrame, Setpoint, Telemetry, decode, encode
from asfm.sim.vehicle import SimVehicle
from asfm.sim.world import default_predictor

pytestmark = pytest.mark.integration

SITE = "lab"
NAMES = ["bravo", "alpha"]  # in no order: ranks come from the sorted names (alpha 0, bravo 1)
HUMAN = (1.4, 0.0, 0.0)
BRAVO_AIR = (3.0, 1.0, 1.5)  # the fake neighbour, hovering
SP = (0.4, -0.2, 0.0)  # its setpoint, as its telemetry says
FEED_HZ = 50.0
RATE_HZ = 25.0  # two daemons share two cores with everything else


def _config(drone: str, udp: int, **drones):
    return load_config(None, {
        "site": SITE, "drone": drone, "bodies": {"drone": drone},
        "drones": {"names": NAMES, "telemetry_timeout_s": 0.3, "margin_rate_mps": 1.0, "margin_max_m": 1.0,
                   **drones},
        "mavlink": {"url": f"udpin:127.0.0.1:{udp}", "heartbeat_timeout_s": 0.8, "command_timeout_s": 0.5},
        "control": {"rate_hz": RATE_HZ, "takeoff_height_m": 1.5, "takeoff_timeout_s": 15.0},
        "supervisor": {"drone_timeout_s": 0.5, "drone_land_timeout_s": 3.0},
    })


def _sim(udp: int, home=(0.0, 0.0, 0.0)) -> SimVehicle:
    return SimVehicle(f"udpout:127.0.0.1:{udp}", autopilot="px4", home_enu=home, heartbeat_rate_hz=5.0,
                      status_rate_hz=5.0, takeoff_speed_mps=3.0, velocity_tau_s=0.1)


class Feed(threading.Thread):
    """The mocap system: the human, every simulated drone where it truly is, and the fake
    bodies of ``others`` (a position, or None: not in the frame), at FEED_HZ."""

    def __init__(self, session, key: str, sims: dict[str, SimVehicle], others: dict | None = None) -> None:
        super().__init__(name="test-mocap-feed", daemon=True)
        self.pub = MocapPublisher(session, key)
        self.sims, self.others = sims, dict(others or {})
        self._halt = threading.Event()

    def run(self) -> None:
        seq, next_s = 0, time.monotonic()
        while not self._halt.is_set():
            seq += 1
            bodies = [Body(name="human", kind="human", position=HUMAN)]
            for name, sim in self.sims.items():
                ts = sim.true_state()
                bodies.append(Body(name=name, kind="drone", position=ts.position, orientation=ts.orientation))
            bodies += [Body(name=n, kind="drone", position=p) for n, p in list(self.others.items())
                       if p is not None]
            self.pub.put(encode(MocapFrame(seq=seq, stamp_s=time.monotonic(), source="test", bodies=bodies)))
            next_s += 1.0 / FEED_HZ
            self._halt.wait(max(0.0, next_s - time.monotonic()))

    def stop(self) -> None:
        self._halt.set()
        self.join(2.0)
        self.pub.undeclare()


class NeighbourTelemetry(threading.Thread):
    """bravo's daemon as alpha hears it: FOLLOW telemetry with the setpoint SP at 50 Hz, which
    falls ``silent`` on demand; crafted payloads slip in with the next sequence number."""

    def __init__(self, session, drone: str = "bravo") -> None:
        super().__init__(name="test-neighbour", daemon=True)
        self.pub = session.declare_publisher(Keys(SITE, drone).telemetry)
        self.silent = threading.Event()
        self.seq = 0
        self._inject: deque[Callable[[int], bytes]] = deque()
        self._halt = threading.Event()

    def inject(self, make: Callable[[int], bytes]) -> None:
        self._inject.append(make)

    def run(self) -> None:
        while not self._halt.is_set():
            while self._inject:
                self.seq += 1
                self.pub.put(self._inject.popleft()(self.seq))
            if not self.silent.is_set():
                self.seq += 1
                self.pub.put(encode(_telemetry(self.seq)))
            self._halt.wait(0.02)

    def stop(self) -> None:
        self._halt.set()
        self.join(2.0)
        self.pub.undeclare()


def _telemetry(seq: int, velocity=SP, source: str = "bravo") -> Telemetry:
    """bravo's daemon's telemetry, braking for a drone (its drone guard on: it shares)."""
    return Telemetry(seq=seq, stamp_s=time.monotonic(), state="FOLLOW", setpoint=Setpoint(velocity=velocity),
                     source=source, guards=["drone_limit"])


class Rig(DaemonRig):
    """alpha's daemon, its simulated vehicle, and bravo faked: a hovering body in the mocap and
    its daemon's telemetry."""

    def __init__(self, **drones) -> None:
        udp = free_port(socket.SOCK_DGRAM)
        super().__init__(_config("alpha", udp, **drones), _sim(udp))

    def start_feed(self) -> None:
        self.feed = Feed(self.session, self.keys.mocap_for("test"), {"alpha": self.sim}, {"bravo": BRAVO_AIR})
        self.neighbour = NeighbourTelemetry(self.session)
        self.feed.start()
        self.neighbour.start()

    def stop_feed(self) -> None:
        self.neighbour.stop()
        self.feed.stop()

    def bravo(self):
        """bravo as alpha's latest telemetry reports it."""
        t = self.latest()
        return None if t is None else next((n for n in t.drones if n.name == "bravo"), None)

    def bravo_since(self, t0: float) -> list:
        return [n for t in self.since(t0) for n in t.drones if n.name == "bravo"]


def _lines(caplog, text: str) -> list[str]:
    return [r.getMessage() for r in caplog.records if text in r.getMessage()]


def test_a_neighbours_setpoint_sharing_its_silence_margin_and_bad_telemetry(caplog):
    """alpha's scene holds bravo from the mocap with bravo's telemetry setpoint, sharing; bravo's
    telemetry silent: not sharing, and a margin that grows with the silence to its cap; back:
    sharing again. Undecodable, implausible, repeated and foreign telemetry is counted and
    logged once per cause, and bravo's good telemetry goes on being used."""
    async def scenario():
        async with Rig() as rig:
            await rig.wait(lambda: (n := rig.bravo()) is not None and n.sharing, 10, "bravo sharing")
            n, t = rig.bravo(), rig.latest()
            assert n.present and n.rank == 1 and n.state == "FOLLOW" and n.margin_m == 0.0 and not n.vanished
            assert n.distance_m == pytest.approx(math.dist(BRAVO_AIR, t.drone_position), abs=0.05)
            assert t.nearest_drone_m == n.distance_m
            scene = rig.daemon.tracker.scene(time.monotonic())
            np.testing.assert_array_equal(scene.drones_pos, [BRAVO_AIR])
            np.testing.assert_array_equal(scene.drones_setpoint, [SP])
            assert scene.drones_sharing.tolist() == [True] and scene.drones_rank.tolist() == [1.0]
            assert float(scene.own_rank) == 0.0
            st = await rig.status()
            assert [d.name for d in st.drones] == ["bravo"] and st.drones[0].sharing
            assert st.nearest_drone_m is not None

            # bravo's daemon falls silent: its mocap track stays, its share and setpoint go
            t0 = time.monotonic()
            rig.neighbour.silent.set()
            await rig.wait(lambda: (n := rig.bravo()) is not None and n.margin_m >= 1.0, 15,
                           "bravo's margin at its cap")
            silent = [n for n in rig.bravo_since(t0) if not n.sharing]
            margins = [n.margin_m for n in silent]
            assert margins == sorted(margins) and margins[-1] == 1.0 and len(set(margins)) >= 2, margins
            for n in silent:  # m = min(margin_max_m, margin_rate_mps · silence)
                assert n.present and n.margin_m == pytest.approx(min(1.0, n.telemetry_age_s), abs=1e-9)
            scene = rig.daemon.tracker.scene(time.monotonic())
            assert scene.drones_sharing.tolist() == [False] and scene.drones_margin_m.tolist() == [1.0]
            rig.neighbour.silent.clear()
            await rig.wait(lambda: (n := rig.bravo()) is not None and n.sharing and n.margin_m == 0.0, 10,
                           "bravo sharing again")

            # bad and foreign telemetry
            before = dict(rig.latest().counters)
            foreign = rig.session.declare_publisher(Keys(SITE, "charlie").telemetry)
            with caplog.at_level(logging.WARNING, logger="asfm.daemon.tracker"):
                rig.neighbour.inject(lambda seq: b"\xc1 not msgpack")
                rig.neighbour.inject(lambda seq: encode(_telemetry(seq, velocity=(math.nan, 0.0, 0.0))))
                rig.neighbour.inject(lambda seq: encode(_telemetry(seq - 3)))  # a repeat
                for k in range(2):
                    foreign.put(encode(_telemetry(k + 1)))

                def grown(name: str) -> int:
                    return rig.latest().counters[name] - before[name]

                await rig.wait(lambda: (grown("neighbour_bad"), grown("neighbour_old"),
                                        grown("neighbour_foreign")) == (2, 1, 2), 10,
                               f"bad telemetry counted (before: {before})")
                await rig.settle(0.3)  # bravo's good telemetry goes on: none of it counted as bad
                counted = (grown("neighbour_bad"), grown("neighbour_old"), grown("neighbour_foreign"))
                assert counted == (2, 1, 2), counted
                assert grown("neighbour_telemetry") > 0 and rig.bravo().sharing
            foreign.undeclare()
            assert len(_lines(caplog, "'charlie' ignored: it is not in drones.names")) == 1
            assert len(_lines(caplog, "undecodable Telemetry")) == 1
            assert len(_lines(caplog, "is non-finite or faster than")) == 1
            assert len(_lines(caplog, "is not after its last")) == 1
            assert rig.bad_messages == 0 and not rig.task.done()

    run(scenario(), timeout_s=120.0)


def test_a_neighbour_gone_from_the_mocap_in_flight_is_held_where_it_was_and_reported(caplog):
    """bravo (flying, its telemetry fresh) disappears from the mocap: alpha keeps it at its last
    pose, at rest, as a drone that does not share, reports it vanished (telemetry, status, one
    log line), and lets it go vanished_hold_s after it was last seen."""
    async def scenario():
        async with Rig(vanished_hold_s=3.0) as rig:
            await rig.wait(lambda: (n := rig.bravo()) is not None and n.sharing, 10, "bravo sharing")
            with caplog.at_level(logging.INFO, logger="asfm.daemon.tracker"):
                rig.feed.others["bravo"] = None
                await rig.wait(lambda: (n := rig.bravo()) is not None and n.vanished, 10, "bravo vanished")
                n = rig.bravo()
                assert n.present and not n.sharing and n.margin_m > 0.0
                scene = rig.daemon.tracker.scene(time.monotonic())
                assert scene.drones_mask.tolist() == [True] and scene.drones_sharing.tolist() == [False]
                np.testing.assert_array_equal(scene.drones_pos, [BRAVO_AIR])
                np.testing.assert_array_equal(scene.drones_vel, [[0.0, 0.0, 0.0]])
                st = await rig.status()
                assert [d.name for d in st.drones if d.vanished] == ["bravo"]
                assert st.counters["neighbour_vanished"] == 1
                await rig.wait(lambda: (n := rig.bravo()) is not None and not n.present, 15,
                               "bravo let go after vanished_hold_s")
                assert not rig.bravo().vanished and rig.latest().nearest_drone_m is None
                assert rig.daemon.tracker.scene(time.monotonic()).drones_mask.tolist() == [False]
            gone = _lines(caplog, "gone from the mocap while flying")
            assert len(gone) == 1 and gone[0].startswith("drone 'bravo' gone"), gone
            assert rig.latest().counters["neighbour_vanished"] == 1 and not rig.task.done()

    run(scenario(), timeout_s=120.0)


# ====================================================================== two daemons


def _router(endpoint: str):
    """A Zenoh router on loopback: the daemons, the feed and the operator are its clients."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", f'["{endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    return open_session(conf, what="test router")


@pytest.mark.slow
def test_two_daemons_rank_alike_see_each_other_and_ctl_drone_commands_each(capsys, caplog):
    """alpha and bravo, each its own daemon and simulated vehicle, on one site through a router:
    each daemon sees the other with the rank the other gives itself; `asfm ctl status --drone`
    answers for the drone named; `asfm ctl takeoff --drone alpha` flies alpha alone, and bravo's
    daemon counts on alpha's half (sharing, alpha's setpoints) only while alpha brakes for a
    drone; `asfm watch --all --once` prints one line per drone; a third config naming alpha again
    is refused in one line naming the drone."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    udp = {n: free_port(socket.SOCK_DGRAM) for n in NAMES}
    homes = {"alpha": (0.0, 0.0, 0.0), "bravo": (-3.0, 3.0, 0.0)}

    def cli(*argv: str) -> tuple[int, str]:
        rc = main([*argv, "--site", SITE, "--zenoh-endpoint", endpoint])
        return rc, capsys.readouterr().out

    async def scenario():
        router = await asyncio.to_thread(_router, endpoint)
        sims = {n: _sim(udp[n], homes[n]).start() for n in NAMES}
        daemons = {n: Daemon(_config(n, udp[n]), predictor=default_predictor(),
                             zenoh_config=make_config("client", endpoint=endpoint)) for n in NAMES}
        tasks = {n: asyncio.ensure_future(d.run()) for n, d in daemons.items()}
        session = feed = None
        alpha_setpoints: set[tuple] = set()
        alpha_guards: set[str] = set()

        def on_alpha(sample) -> None:
            t = decode(Telemetry, sample.payload.to_bytes())
            if t.setpoint is not None:
                alpha_setpoints.add(tuple(t.setpoint.velocity))
            alpha_guards.update(t.guards)

        async def wait(pred, what: str, timeout_s: float = 20.0) -> None:
            deadline = time.monotonic() + timeout_s
            while not pred():
                for n, task in tasks.items():
                    assert not task.done(), f"{n}'s daemon exited: {task.result()}"
                assert time.monotonic() < deadline, f"no {what} within {timeout_s:g} s"
                await asyncio.sleep(0.05)

        def sees(me: str, other: str):
            return next((n for n in daemons[me].tracker.neighbour_report if n.name == other), None)

        try:
            session = await asyncio.to_thread(open_session, make_config("client", endpoint=endpoint),
                                              what="test operator")
            sub = session.declare_subscriber(Keys(SITE, "alpha").telemetry, on_alpha)
            feed = Feed(session, Keys(SITE).mocap_for("test"), sims)
            feed.start()
            await wait(lambda: all(d.vehicle.state().connected for d in daemons.values()), "vehicle links")
            await wait(lambda: (a := sees("alpha", "bravo")) is not None and a.present
                       and (b := sees("bravo", "alpha")) is not None and b.present, "each seeing the other")
            assert (daemons["alpha"].tracker.own_rank, daemons["bravo"].tracker.own_rank) == (0, 1)
            assert sees("alpha", "bravo").rank == daemons["bravo"].tracker.own_rank
            assert sees("bravo", "alpha").rank == daemons["alpha"].tracker.own_rank

            for me, other in (("alpha", "bravo"), ("bravo", "alpha")):
                rc, out = await asyncio.to_thread(cli, "ctl", "status", "--drone", me)
                st = json.loads(out)
                assert rc == 0 and st["drone"] == me and st["state"] == "IDLE"
                assert [(d["name"], d["rank"], d["present"]) for d in st["drones"]] == \
                    [(other, {"alpha": 0, "bravo": 1}[other], True)]
                apart = math.dist(homes["alpha"], homes["bravo"])
                assert st["nearest_drone_m"] == pytest.approx(apart, abs=0.1)

            rc, out = await asyncio.to_thread(cli, "ctl", "takeoff", "--drone", "alpha", "--wait", "40")
            assert rc == 0 and "takeoff: done, FOLLOW" in out, out
            rc, out = await asyncio.to_thread(cli, "ctl", "status", "--drone", "bravo")
            assert json.loads(out)["state"] == "IDLE"  # only alpha was told

            # alpha follows, braking for no drone: bravo's daemon does not count on it taking a half
            await wait(lambda: (a := sees("bravo", "alpha")) is not None and a.state == "FOLLOW",
                       "bravo seeing alpha follow")
            assert not sees("bravo", "alpha").sharing

            # a drone no daemon of the site flies, put beside alpha: avoided, with the full margin (never
            # heard), and alpha's drone guards say so in its telemetry and its status
            p = sims["alpha"].true_state().position
            with caplog.at_level(logging.WARNING, logger="asfm.daemon.tracker"):
                feed.others["zulu"] = (p[0] + 0.8, p[1], p[2])
                await wait(lambda: alpha_guards & {"drone_limit", "drone_escape"}, "alpha's drone guards")

                def guards_in_status() -> list[str]:
                    for _ in range(100):
                        st = query_status(session, Keys(SITE, "alpha"), 2.0)
                        if st is not None and st.drone_guards:
                            return st.drone_guards
                        time.sleep(0.05)
                    return []

                assert set(await asyncio.to_thread(guards_in_status)) <= {"drone_limit", "drone_escape"}
                # alpha braking for a drone: bravo's daemon flies with alpha's commands, sharing
                await wait(lambda: sees("bravo", "alpha").sharing, "bravo seeing alpha share")
                scene = daemons["bravo"].tracker.scene(time.monotonic())
                assert scene.drones_sharing.tolist() == [True, False]  # alpha; zulu, whom no daemon flies
                used = tuple(scene.drones_setpoint[0].tolist())
                # one alpha published (the test's own subscriber may hear it a moment after bravo)
                await wait(lambda: used in alpha_setpoints, "bravo's setpoint of alpha among alpha's",
                           timeout_s=2.0)
                assert await asyncio.to_thread(guards_in_status)
            zulu = sees("alpha", "zulu")
            assert zulu.present and zulu.rank == -1 and not zulu.sharing and zulu.margin_m == 1.0
            assert len(_lines(caplog, "'zulu' is a drone not in drones.names")) == 2  # once per daemon

            rc, out = await asyncio.to_thread(cli, "watch", "--all", "--once")
            lines = out.splitlines()
            assert rc == 0 and [ln.split(":")[0] for ln in lines[:2]] == ["alpha", "bravo"], out
            assert "drones bravo" in lines[0] and "drones alpha" in lines[1], out

            # the same drone configured on a second daemon: refused, one line naming it, exit 2
            again = Daemon(_config("alpha", free_port(socket.SOCK_DGRAM)), predictor=default_predictor(),
                           zenoh_config=make_config("client", endpoint=endpoint))
            with caplog.at_level(logging.ERROR, logger="asfm.daemon"):
                assert await asyncio.wait_for(again.run(), 30.0) == 2
            refused = [r.getMessage() for r in caplog.records if "already flown" in r.getMessage()]
            assert len(refused) == 1 and refused[0].startswith("drone 'alpha' on site 'lab' is already flown")
            assert not any(t.done() for t in tasks.values())
            sub.undeclare()
        finally:
            if feed is not None:
                feed.stop()
            for d in daemons.values():
                d.stop()
            for task in tasks.values():
                await asyncio.wait_for(task, 15.0)
            if session is not None:
                await asyncio.to_thread(session.close)
            for sim in sims.values():
                sim.stop()
            await asyncio.to_thread(router.close)

    run(scenario(), timeout_s=240.0)

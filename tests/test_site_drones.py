"""A hardened site with several drones: one identity per drone daemon (``asfm site init --drone A
--drone B``), the site router holding the access control (``drivers/zenoh_site_drones.py``).

The end-to-end tests run on loopback TLS with certificates the test generates: the router is
``asfm site router`` with the site's ``router.json5``, the daemons the real ``asfm run`` with
their ``daemon-<drone>.json5`` (no vehicle: the MAVLink side waits on a free port), the other
members Zenoh sessions opened here with their generated configs. What is asserted is what the
sessions received and what the daemons counted and logged; every wait is a deadline.
"""

from __future__ import annotations

import json
import logging
import stat
import time
from pathlib import Path

import pytest
from test_security import Output, asfm, control, free_port, open_member, spawn, stop

from asfm.daemon.tracker import Tracker
from asfm.drivers.site_pki import common_name, load_cert
from asfm.drivers.zenoh_io import MocapPublisher, config_identity, make_config
from asfm.drivers.zenoh_site_drones import daemon_name
from asfm.schemas import (
    Body,
    DaemonStatus,
    Keys,
    MocapFrame,
    SchemaError,
    Setpoint,
    Telemetry,
    decode,
    encode,
)

SITE = "lab"
DRONES = ("alpha", "bravo")
MEMBERS = {"alice": "operator", "wall": "viewer", "optitrack": "mocap"}
A, B = Keys(SITE, "alpha"), Keys(SITE, "bravo")


def _conf(path: Path) -> dict:
    return json.loads("\n".join(s for s in path.read_text().splitlines() if not s.startswith("//")))


def _init(d: Path, *drones: str, extra: tuple[str, ...] = ()):
    return asfm("site", "init", str(d), *[a for n in drones for a in ("--drone", n)],
                *[a for n, role in MEMBERS.items() for a in (f"--{role}", n)], *extra)


# ---------------------------------------------------------------------------------- no sessions


def test_site_init_with_three_drones_writes_a_daemon_identity_each(tmp_path):
    d = tmp_path / "site"
    r = _init(d, "alpha", "bravo", "charlie")
    assert r.returncode == 0, r.stderr
    daemons = [daemon_name(n) for n in ("alpha", "bravo", "charlie")]
    identities = [*daemons, *MEMBERS, "router"]
    want = {"ca.crt", "ca.key", "credentials.txt", "router.json5"}
    want |= {f"{n}.{ext}" for n in identities for ext in ("crt", "key")}
    want |= {f"{n}.json5" for n in [*daemons, *MEMBERS]}
    assert {p.name for p in d.iterdir()} == want  # no daemon.json5: no daemon listens
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    for p in d.iterdir():
        mode = stat.S_IMODE(p.stat().st_mode)
        assert mode == (0o644 if p.suffix == ".crt" else 0o600), (p.name, oct(mode))
    ca = load_cert(d / "ca.crt")
    for n in identities:
        cert = load_cert(d / f"{n}.crt")
        cert.verify_directly_issued_by(ca)
        assert common_name(cert) == n
    creds = dict(line.split(":", 1) for line in (d / "credentials.txt").read_text().splitlines())
    assert set(creds) == {*daemons, *MEMBERS}  # the router only listens: no password of its own
    for n in [*daemons, *MEMBERS]:  # every session a client of the router, as its own identity
        conf = _conf(d / f"{n}.json5")
        assert conf["mode"] == "client" and conf["listen"]["endpoints"] == []
        assert conf["connect"]["endpoints"] == ["tls/127.0.0.1:7450"]
        assert config_identity(make_config(config_file=d / f"{n}.json5")) == n
        assert conf["transport"]["auth"]["usrpwd"] == {"user": n, "password": creds[n]}
    router = _conf(d / "router.json5")
    assert router["mode"] == "router" and router["access_control"]["default_permission"] == "deny"
    assert "router.json5" in r.stdout and "daemon-charlie.json5" in r.stdout


def test_the_rules_give_each_daemon_its_own_drone_only(tmp_path):
    d = tmp_path / "site"
    assert _init(d, *DRONES).returncode == 0
    acl = _conf(d / "router.json5")["access_control"]
    rules = {r["id"]: r for r in acl["rules"]}
    policy = {p["subjects"][0]: p["rules"] for p in acl["policies"]}
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert subjects["daemon-alpha"] == {"id": "daemon-alpha", "cert_common_names": ["daemon-alpha"],
                                        "usernames": ["daemon-alpha"]}

    def allowed(who: str, message: str, flow: str) -> set[str]:
        return {k for rid in policy[who] for k in rules[rid]["key_exprs"]
                if message in rules[rid]["messages"] and flow in rules[rid]["flows"]}

    assert allowed("daemon-alpha", "put", "ingress") == {A.telemetry, A.vehicle, A.events}
    assert allowed("daemon-alpha", "declare_queryable", "ingress") == {A.status, A.control_all}
    assert allowed("daemon-alpha", "query", "ingress") == set()  # it commands nobody
    assert allowed("daemon-alpha", "query", "egress") == {A.status, A.control_all}
    assert allowed("daemon-alpha", "liveliness_token", "ingress") == {A.daemon}
    assert allowed("daemon-alpha", "declare_subscriber", "ingress") == {A.mocap, A.all_drones_telemetry}
    for who in ("daemon-alpha", "daemon-bravo"):  # nothing of the other drone's to publish or serve
        own = who.removeprefix("daemon-")
        for message in ("put", "reply", "declare_queryable", "liveliness_token"):
            assert all(f"/{own}/" in k for k in allowed(who, message, "ingress")), (who, message)
    assert allowed("alice", "query", "ingress") == {A.status, B.status, A.control_for("alice"),
                                                   B.control_for("alice")}
    assert allowed("wall", "query", "ingress") == {A.status, B.status}
    assert allowed("optitrack", "put", "ingress") == {A.mocap_for("optitrack"), A.sim_truth}


def test_a_drone_given_twice_and_daemon_endpoints_with_several_drones_are_one_line(tmp_path):
    r = _init(tmp_path / "a", "alpha", "bravo", "alpha")
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        "asfm: error: site init: drone 'alpha' is given twice (one daemon per drone)"]
    r = _init(tmp_path / "b", *DRONES, extra=("--daemon-endpoint", "tls/gs.local:7450"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--router-endpoint" in r.stderr
    r = _init(tmp_path / "c", "alpha", "al pha")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "one key chunk" in r.stderr
    r = _init(tmp_path / "d", "alpha", "daemon", extra=("--operator", "daemon-alpha"))
    assert r.returncode == 2 and "'daemon-alpha' is given twice" in r.stderr
    assert not any((tmp_path / n).exists() for n in "abc")


def test_one_drone_is_the_one_daemon_site(tmp_path):
    """A single --drone writes exactly what no --drone writes (the template, byte for byte)."""
    from asfm.cli.site_cmd import SHIPPED_TEMPLATE_ARGS

    shipped = Path(__file__).resolve().parents[1] / "deploy" / "zenoh" / "secure"
    r = asfm("site", "init", str(tmp_path / "t"), "--template", "--drone", "drone1", *SHIPPED_TEMPLATE_ARGS)
    assert r.returncode == 0, r.stderr
    assert {p.name: p.read_text() for p in (tmp_path / "t").iterdir()} == \
        {p.name: p.read_text() for p in shipped.iterdir()}
    r = asfm("site", "init", str(tmp_path / "s"), "--drone", "drone2")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "s" / "daemon.json5").exists() and not (tmp_path / "s" / "router.json5").exists()


# ---------------------------------------------------------------------------------- the identity check


def test_a_neighbours_telemetry_whose_source_is_not_its_drone_is_refused(caplog):
    """bravo's key carrying telemetry whose source is not bravo (alpha's, or none): not used, counted,
    one log line; bravo keeps its mocap pose, not sharing, with the growing margin of a silent one."""
    tr = Tracker(site_drones=("alpha", "bravo", "charlie"), own_drone="charlie", drone_name="charlie",
                 telemetry_timeout_s=0.3, margin_rate_mps=1.0, margin_max_m=1.0, vanished_hold_s=2.0)

    def frame(seq: int, t: float) -> MocapFrame:
        return MocapFrame(seq=seq, stamp_s=t, source="test", bodies=[
            Body(name="human", kind="human", position=(1.4, 0.0, 0.0)),
            Body(name="charlie", kind="drone", position=(0.0, 0.0, 1.5)),
            Body(name="bravo", kind="drone", position=(3.0, 0.0, 1.5))])

    def tel(seq: int, source: str) -> Telemetry:
        return Telemetry(seq=seq, state="FOLLOW", setpoint=Setpoint(velocity=(0.4, 0.0, 0.0)), source=source)

    with caplog.at_level(logging.WARNING, logger="asfm.daemon.tracker"):
        for i in range(20):
            t = 1.0 + 0.02 * i
            assert tr.ingest(frame(i + 1, t), t)
            assert not tr.neighbour_telemetry("bravo", tel(i + 1, "alpha" if i % 2 else ""), t)
        s = tr.scene(t)
    n = next(x for x in tr.neighbour_report if x.name == "bravo")
    assert tr.counters.neighbour_impostor == 20 and tr.counters.neighbour_telemetry == 0
    assert n.present and not n.sharing and n.telemetry_age_s is None and n.margin_m == pytest.approx(1.0)
    assert not s.drones_sharing.any()  # charlie takes the whole correction
    lines = [r.getMessage() for r in caplog.records if "its source is" in r.getMessage()]
    assert len(lines) == 1 and "drone 'bravo'" in lines[0], lines
    # bravo's own daemon's telemetry is used
    assert tr.neighbour_telemetry("bravo", tel(21, "bravo"), t + 0.02)
    assert tr.counters.neighbour_telemetry == 1


def test_a_daemon_alone_says_no_source_and_with_drones_its_own():
    """``source`` is an added field: left out while empty (the earlier release's bytes)."""
    alone = Telemetry(seq=1, state="IDLE")
    assert b"source" not in encode(alone)
    assert decode(Telemetry, encode(Telemetry(seq=1, state="IDLE", source="alpha"))).source == "alpha"
    with pytest.raises(SchemaError, match="source"):
        decode(Telemetry, encode(Telemetry(seq=1, state="IDLE", source="x" * 65)))


# ---------------------------------------------------------------------------------- on loopback TLS

def _daemon_config(d: Path, drone: str) -> Path:
    p = d / f"{drone}.toml"
    p.write_text(f'site = "{SITE}"\ndrone = "{drone}"\n[bodies]\ndrone = "{drone}"\n'
                 f'[drones]\nnames = {json.dumps(list(DRONES))}\n'
                 "[model.guards]\nfence_min = [-5.0, -5.0, 0.3]\nfence_max = [5.0, 5.0, 4.0]\n")
    return p


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    """The site, its router and one real daemon per drone."""
    d = tmp_path_factory.mktemp("fleet")
    site = d / "site"
    r = _init(site, *DRONES, extra=("--router-endpoint", f"tls/127.0.0.1:{free_port()}"))
    assert r.returncode == 0, r.stderr
    procs = []
    try:
        router = spawn("site", "router", "--zenoh-config", str(site / "router.json5"))
        procs.append(router)
        out = {"router": Output(router)}
        out["router"].wait_for("asfm site router: up", 15.0)
        for drone in DRONES:
            p = spawn("run", "--config", str(_daemon_config(d, drone)),
                      "--zenoh-config", str(site / f"{daemon_name(drone)}.json5"),
                      "--mavlink-url", f"udpin:127.0.0.1:{free_port()}", "--cpu-latency-us", "-1")
            procs.append(p)
            out[drone] = Output(p)
        for drone in DRONES:
            out[drone].wait_for("asfm daemon up", 30.0)
        yield {"dir": site, "out": out}
    finally:
        for p in reversed(procs):
            stop(p)


def _status(session, keys: Keys, timeout_s: float = 2.0) -> DaemonStatus | None:
    for r in session.get(keys.status, timeout=timeout_s):
        if r.ok is not None:
            return decode(DaemonStatus, r.ok.payload.to_bytes())
    return None


def _until(what: str, fn, timeout_s: float = 20.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = fn()
        if got:
            return got
        time.sleep(0.1)
    raise AssertionError(f"{what}: not within {timeout_s:g} s")


@pytest.mark.integration
def test_each_daemon_hears_the_other_and_the_operator_commands_both(fleet):
    d, out = fleet["dir"], fleet["out"]
    with open_member(d / "alice.json5") as alice, open_member(d / "optitrack.json5") as mocap:
        for k, other in ((A, "bravo"), (B, "alpha")):  # each used the other's telemetry (its source checked)
            st = _until(f"{k.drone} hears {other}", lambda k=k: (
                s if (s := _status(alice, k)) is not None and s.counters.get("neighbour_telemetry", 0) > 0
                else None))
            assert st.drone == k.drone and st.counters["neighbour_impostor"] == 0, st.counters
        # the mocap bridge's frames reach both daemons through the router
        pub = MocapPublisher(mocap, A.mocap_for("optitrack"))
        seq = 0

        def both_saw() -> bool:
            nonlocal seq
            for _ in range(5):
                seq += 1
                pub.put(encode(MocapFrame(seq=seq, stamp_s=time.monotonic(), source="optitrack", bodies=[
                    Body(name="human", kind="human", position=(1.0, 2.0, 0.9))])))
                time.sleep(0.02)
            return all((s := _status(alice, k)) is not None and s.human_seen for k in (A, B))

        _until("both daemons see the mocap bridge's human", both_saw)
        pub.undeclare()
        for k in (A, B):  # alice commands each, as alice
            replies = control(alice, k.control_for("alice"), "land", operator="alice")
            assert len(replies) == 1 and replies[0].ok and replies[0].operator == "alice", replies
            out[k.drone].wait_for("operator alice land", 5.0)
    # and so does `asfm ctl --drone NAME` with the operator's one config
    r = asfm("ctl", "status", "--drone", "bravo", "--site", SITE, "--zenoh-config", str(d / "alice.json5"))
    assert r.returncode == 0 and "bravo" in r.stdout, r.stdout + r.stderr
    # the daemons' own traffic needs nothing the router's rules refuse
    assert "zenoh refused" not in out["router"].text(), out["router"].text()[-3000:]


@pytest.mark.integration
def test_a_daemon_identity_can_neither_impersonate_nor_command_another(fleet):
    """alpha's identity putting bravo's telemetry or the mocap, or querying bravo's control: dropped
    at the router, on alpha's link; the genuine traffic flows on; the router logs who it refused."""
    d, out = fleet["dir"], fleet["out"]
    with (open_member(d / "daemon-alpha.json5") as forger, open_member(d / "wall.json5") as wall,
          open_member(d / "alice.json5") as alice):
        seen: list[Telemetry] = []
        sub = wall.declare_subscriber(B.telemetry,
                                      lambda s: seen.append(decode(Telemetry, s.payload.to_bytes())))
        _until("the viewer receives bravo's telemetry", lambda: len(seen) > 5)
        a0 = _status(alice, A).counters
        forged = forger.declare_publisher(B.telemetry)
        fake_mocap = forger.declare_publisher(A.mocap_for("optitrack"))
        human = [Body(name="human", kind="human", position=(4.0, 4.0, 0.9))]
        for i in range(20):  # a sequence far ahead: had one got through, bravo's own would be "old"
            forged.put(encode(Telemetry(seq=10**9 + i, state="FOLLOW", reason="forged", source="bravo",
                                        setpoint=Setpoint(velocity=(2.0, 0.0, 0.0)))))
            fake_mocap.put(encode(MocapFrame(seq=10**6 + i, stamp_s=time.monotonic(), source="optitrack",
                                             bodies=human)))
            time.sleep(0.01)
        n = len(seen)
        _until("bravo's genuine telemetry goes on after the forgeries", lambda: len(seen) > n + 20)
        assert not any(t.reason == "forged" for t in seen)
        a1 = _status(alice, A).counters
        assert a1["neighbour_old"] == a0["neighbour_old"] and a1["frames"] == a0["frames"], (a0, a1)
        # commands: none of alpha's queries reaches bravo, under any operator's key
        log0 = out["bravo"].text()
        for key in (B.control_for("alice"), B.control_for("daemon-alpha"), B.control, B.status):
            assert control(forger, key, "land", operator="alice", timeout_s=1.0) == [], key
        assert "operator " not in out["bravo"].text()[len(log0):]
        # nor may a viewer command, nor alice use another operator's key
        assert control(wall, B.control_for("wall"), "land", timeout_s=1.0) == []
        assert control(alice, B.control_for("bob"), "land", timeout_s=1.0) == []
        del sub
    text = out["router"].wait_for(f"on {B.telemetry}", 5.0)
    line = next(s for s in text.splitlines() if f"on {B.telemetry}" in s)
    assert "zenoh refused a put from CertCommonName(daemon-alpha)+Username(daemon-alpha)" in line, line


@pytest.mark.integration
def test_a_second_daemon_for_a_drone_refuses_and_no_other_identity_can_hold_its_token(fleet, tmp_path):
    """The one-daemon-per-drone token works through the router; bravo's identity cannot declare
    alpha's token (which would keep alpha's daemon from starting)."""
    d = fleet["dir"]
    r = asfm("run", "--config", str(_daemon_config(tmp_path, "alpha")),
             "--zenoh-config", str(d / "daemon-alpha.json5"),
             "--mavlink-url", f"udpin:127.0.0.1:{free_port()}", "--cpu-latency-us", "-1")
    assert r.returncode == 2 and "already flown by another asfm daemon" in r.stderr, r.stderr[-2000:]
    with open_member(d / "daemon-bravo.json5") as bravo, open_member(d / "wall.json5") as wall:
        token = bravo.liveliness().declare_token(Keys(SITE, "charlie").daemon)
        seen = _until("bravo's own token", lambda: [
            str(x.ok.key_expr) for x in wall.liveliness().get(f"asfm/{SITE}/*/daemon", timeout=2.0)
            if x.ok is not None] or None)
        assert f"asfm/{SITE}/charlie/daemon" not in seen and B.daemon in seen, seen
        token.undeclare()
    # refused at the router, on bravo's link (not merely late)
    fleet["out"]["router"].wait_for(
        f"CertCommonName(daemon-bravo)+Username(daemon-bravo) on asfm/{SITE}/charlie/daemon", 5.0)

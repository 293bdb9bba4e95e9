"""The demo's verdict is about safety too, and every counter the daemon keeps is on one list.

The verdict (``asfm.sim.verdict``) on synthetic reports: a person inside the separation floor,
a contact, a landing the demo did not ask for, following cut short: each FAILs and says which;
a clean flight PASSes. The demo's report, built from telemetry as its recorder receives it,
names the person of a breach from the mocap frame. The counter list (``asfm.schemas.counters``)
holds every name the runtime and the tracker keep.
"""

from __future__ import annotations

import ast
from pathlib import Path
from types import SimpleNamespace

from asfm.cli.demo_cmd import _Recorder, build_report
from asfm.daemon.model.params import GuardParams
from asfm.schemas import Body, MocapFrame, Telemetry, Transition, encode
from asfm.schemas import counters as cl
from asfm.sim.verdict import (
    CONTACT_M,
    VERDICT_RE,
    gap_closer,
    required_follow_s,
    separation_episodes,
    verdict,
    verdict_line,
)

ROOT = Path(__file__).resolve().parents[1]
FLOOR_M = GuardParams().separation_floor_m

OWN_LAND = {"from": "FOLLOW", "to": "LANDING", "reason": "operator: land", "t_s": 57.1}
CLEAN = {
    "took_off": True, "landed": True, "followed_s": 49.0, "follow_window_s": 52.0,
    "median_companion_error_m": 0.2, "min_separation_m": 1.07, "separation_floor_m": FLOOR_M,
    "floor_breaches": [], "land_requested_s": 57.0, "daemon_exit": 0,
    "state_transitions": [
        {"from": "IDLE", "to": "TAKEOFF", "reason": "operator: takeoff", "t_s": 5.0},
        {"from": "TAKEOFF", "to": "FOLLOW", "reason": "take-off complete", "t_s": 8.0},
        OWN_LAND,
        {"from": "LANDING", "to": "LANDED", "reason": "on the ground", "t_s": 62.0},
    ],
}


def test_a_clean_flight_passes_with_the_summary_line():
    ok, reasons = verdict(CLEAN)
    assert ok and reasons == []
    line = verdict_line(CLEAN)
    assert line == "PASS  took off, followed 49 s, median error 0.20 m, closest person 1.07 m, landed"
    m = VERDICT_RE.match(line)
    assert m and m["verdict"] == "PASS" and m["reasons"] is None and m["closest_m"] == "1.07"


def test_a_person_inside_the_floor_fails_naming_them_the_time_and_the_distance():
    breach = separation_episodes([(31.0, "FOLLOW", 0.7, "ped7", "pedestrian"),
                                  (31.1, "FOLLOW", 0.31, "ped7", "pedestrian"),
                                  (31.2, "FOLLOW", 0.26, "ped7", "pedestrian"),
                                  (31.3, "FOLLOW", 0.4, "ped7", "pedestrian"),
                                  (31.4, "FOLLOW", 0.9, "ped7", "pedestrian")], FLOOR_M)
    assert len(breach) == 1 and breach[0]["distance_m"] == 0.26 and breach[0]["t_s"] == 31.2
    assert breach[0]["contact"] and (breach[0]["start_s"], breach[0]["end_s"]) == (31.1, 31.3)
    report = {**CLEAN, "min_separation_m": 0.26, "floor_breaches": breach}
    ok, reasons = verdict(report)
    said = (f"person 'ped7' came 0.26 m from the drone at t=31.2 s (floor {FLOOR_M:g} m): a contact "
            f"(closer than {CONTACT_M:g} m)")
    assert not ok and reasons == [said]
    line = verdict_line(report)
    assert line.startswith(f"FAIL  {said} — took off, followed 49 s")
    m = VERDICT_RE.match(line)
    assert m and m["verdict"] == "FAIL" and m["closest_m"] == "0.26" and m["landed"] == "landed"
    assert "inside the" in line  # the summary marks the closest person too


def test_a_contact_is_named_as_one_and_an_unknown_person_honestly():
    breach = separation_episodes([(12.0, "HOLD", 0.2, None, None), (12.1, "LANDING", 0.07, None, None)],
                                 FLOOR_M)
    assert breach[0]["contact"] and breach[0]["distance_m"] == 0.07
    ok, reasons = verdict({**CLEAN, "min_separation_m": 0.07, "floor_breaches": breach})
    assert not ok and reasons == [f"a person came 0.07 m from the drone at t=12.1 s (floor {FLOOR_M:g} m): "
                                  f"a contact (closer than {CONTACT_M:g} m)"]
    # A report without the episodes still fails on its minimum separation.
    ok, reasons = verdict({**CLEAN, "min_separation_m": 0.41, "floor_breaches": None})
    assert not ok and reasons == [f"a person came 0.41 m from the drone (floor {FLOOR_M:g} m)"]


def test_separation_counts_only_while_flying_and_each_episode_once():
    samples = [(1.0, "IDLE", 0.1, "human", "human"),  # on the ground, rotors still: not a breach
               (2.0, "TAKEOFF", 0.45, "human", "human"), (2.1, "TAKEOFF", 0.6, "human", "human"),
               (3.0, "FOLLOW", 0.4, "ped1", "pedestrian"), (3.1, "FOLLOW", None, None, None),
               (3.2, "FOLLOW", 0.3, "ped2", "pedestrian"), (3.3, "FOLLOW", 0.28, "ped2", "pedestrian"),
               (9.0, "LANDED", 0.0, "ped3", "pedestrian")]
    eps = separation_episodes(samples, FLOOR_M)
    assert [(e["person"], e["distance_m"]) for e in eps] == [("human", 0.45), ("ped1", 0.4), ("ped2", 0.28)]
    assert [e["contact"] for e in eps] == [False, False, True]
    ok, reasons = verdict({**CLEAN, "floor_breaches": eps, "min_separation_m": 0.28})
    assert reasons[0] == ("the accompanied person 'human' came 0.45 m from the drone at t=2.0 s "
                          f"(floor {FLOOR_M:g} m)")
    many = verdict({**CLEAN, "floor_breaches": eps * 2})[1]
    assert len(many) == 4 and many[-1] == "3 more times inside the floor (report: floor_breaches)"



def test_jitter_at_the_floor_is_one_episode_and_leaving_it_by_the_hysteresis_ends_it():
    # 0.49 / 0.51 / 0.49 at the 0.5 m floor: one episode (the sweep's 0.1 m hysteresis); out to
    # 0.65 and back to 0.45: a second one
    samples = [(t, "FOLLOW", d, "ped45", "pedestrian") for t, d in
               ((35.30, 0.496), (35.32, 0.51), (35.34, 0.494), (35.36, 0.58), (35.5, 0.65), (36.0, 0.45))]
    eps = separation_episodes(samples, FLOOR_M)
    got = [(e["start_s"], e["end_s"], e["distance_m"]) for e in eps]
    assert got == [(35.3, 35.36, 0.494), (36.0, 36.0, 0.45)]
    assert len(separation_episodes(samples, FLOOR_M, hysteresis_m=0.0)) == 3  # without it: one a crossing

def test_a_landing_the_demo_did_not_ask_for_fails_with_its_cause():
    stale = "drone pose stale for 3 s (body 'drone1' missing from the mocap frames)"
    report = {**CLEAN, "followed_s": 6.0, "land_requested_s": None, "state_transitions": [
        *CLEAN["state_transitions"][:2],
        {"from": "HOLD", "to": "LANDING", "reason": stale, "t_s": 14.3},
        {"from": "LANDING", "to": "LANDED", "reason": "on the ground", "t_s": 19.0}]}
    ok, reasons = verdict(report)
    assert not ok
    assert f"landing not asked by the demo at t=14.3 s: {stale}" in reasons
    assert any(r.startswith("following cut short: 6 s of the 52 s asked") for r in reasons)
    assert VERDICT_RE.match(verdict_line(report))["verdict"] == "FAIL"
    # FAILSAFE is never asked for; a land from another operator before the demo's is not the demo's
    for tr in ({"from": "FOLLOW", "to": "FAILSAFE", "reason": "vehicle link lost", "t_s": 30.0},
               {**OWN_LAND, "t_s": 40.0}):
        ok, reasons = verdict({**CLEAN, "state_transitions": [*CLEAN["state_transitions"], tr]})
        assert not ok and len(reasons) == 1 and f"t={tr['t_s']:.1f} s: {tr['reason']}" in reasons[0]
    ok, reasons = verdict({**CLEAN, "state_transitions": [
        *CLEAN["state_transitions"], {"from": "FOLLOW", "to": "IDLE", "reason": "vehicle left guided mode",
                                      "t_s": 20.0}]})
    assert not ok and reasons == ["the daemon stopped commanding in flight at t=20.0 s: vehicle left guided "
                                  "mode"]


def test_following_cut_short_fails_against_the_time_asked():
    # 49 s asked: 6 s of following is far short; 35 s is enough (80 % after 8 s for the take-off)
    ok, reasons = verdict({**CLEAN, "follow_window_s": 49.0, "followed_s": 6.0})
    assert not ok and reasons == ["following cut short: 6 s of the 49 s asked (at least 33 s expected)"]
    assert verdict({**CLEAN, "follow_window_s": 49.0, "followed_s": 35.0})[0]
    assert required_follow_s(7.0) == 0.0  # the 15 s minimum: the window is the take-off alone
    # what the summary already says is not repeated
    none = {**CLEAN, "took_off": False, "landed": False, "median_companion_error_m": None,
            "min_separation_m": None, "followed_s": 0.0, "state_transitions": []}
    assert verdict(none) == (False, ["did NOT take off", "did NOT land"])
    assert verdict_line(none) == "FAIL  did NOT take off, did NOT land"
    line = verdict_line({**CLEAN, "daemon_exit": 3})
    assert line.startswith("FAIL  the demo's daemon exited with status 3 — took off")
    assert verdict({**CLEAN, "daemon_exit": -15})[0]  # stopped by the demo's SIGTERM


# ============================================================================ the demo's report
def _sample(data: bytes):
    return SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: data))


def _tel(seq: int, state: str, nearest: float | None, counters: dict | None = None) -> Telemetry:
    return Telemetry(seq=seq, stamp_s=seq * 0.02, state=state, nearest_person_m=nearest,
                     counters=counters or {})


def test_the_demo_report_names_the_person_from_the_mocap_frame_and_every_counter():
    rec = _Recorder()
    frame = MocapFrame(seq=1, stamp_s=0.0, source="sim", bodies=[
        Body(name="human", kind="human", position=(0.0, 1.2, 1.8)),
        Body(name="ped7", kind="pedestrian", position=(2.36, 0.0, 1.8)),
        Body(name="ped8", kind="pedestrian", position=(5.0, 0.0, 1.8)),
        Body(name="drone1", kind="drone", position=(2.0, 0.0, 1.5)),
        Body(name="obstacle0", kind="obstacle", position=(2.1, 0.0, 0.0))])
    rec.on_mocap(_sample(encode(frame)))
    counters = {**cl.runtime_counters(), "dropped_seq_jump": 100, "glitches": 311, "dropped_stamp": 4,
                "decode_errors": 1, "frames": 900, "from_the_future": 2}
    for i, (state, d) in enumerate([("FOLLOW", 1.0), ("FOLLOW", 0.36), ("FOLLOW", 0.9), ("LANDED", 0.1)]):
        rec.on_tel(_sample(encode(_tel(i, state, d, counters))))
    t0 = rec.telemetry[0][0]
    rec.on_evt(_sample(encode(Transition(from_state="FOLLOW", to_state="LANDING", reason="operator: land"))))
    report = build_report(rec, t0, t0 + 60.0, land_requested=t0 - 1.0, follow_window_s=52.0)
    assert report["floor_breaches"] and report["floor_breaches"][0]["person"] == "ped7"
    assert report["floor_breaches"][0]["kind"] == "pedestrian" and report["contacts"] == 0
    assert report["min_separation_m"] == 0.36 and report["separation_floor_m"] == FLOOR_M
    ok, reasons = verdict({**report, "daemon_exit": 0})
    assert not ok and reasons[0].startswith("person 'ped7' came 0.36 m from the drone at t=")
    # B: every counter by name, dropped_frames the sum of every frame-drop counter
    assert report["dropped_frames"] == 100 + 4 + 1
    assert report["counters"]["glitches"] == 311 and report["counters"]["from_the_future"] == 2
    assert set(report["counters"]) == set(counters)
    assert report["faults"] == {"decode_errors": 1, "dropped_seq_jump": 100, "dropped_stamp": 4,
                                "glitches": 311, "from_the_future": 2}


def test_a_frame_that_disagrees_with_the_telemetry_names_nobody():
    rec = _Recorder()
    rec.on_mocap(_sample(encode(MocapFrame(seq=1, stamp_s=0.0, source="sim", bodies=[
        Body(name="ped7", kind="pedestrian", position=(3.0, 0.0, 1.8)),
        Body(name="drone1", kind="drone", position=(0.0, 0.0, 1.5))]))))
    rec.on_tel(_sample(encode(_tel(0, "FOLLOW", 0.26))))
    report = build_report(rec, rec.telemetry[0][0], rec.telemetry[0][0] + 1)
    assert report["floor_breaches"][0]["person"] is None
    assert verdict({**report, "daemon_exit": 0})[1][0].startswith("a person came 0.26 m")



def _pair(drone_x: tuple[float, float], ped_x: tuple[float, float], dt: float = 0.01):
    """Two mocap frames dt apart: the drone at (x, 0, 1.5), ped7 at (x, 0, 0)."""
    return [MocapFrame(seq=i + 1, stamp_s=i * dt, source="sim", bodies=[
        Body(name="ped7", kind="pedestrian", position=(ped_x[i], 0.0, 0.0)),
        Body(name="drone1", kind="drone", position=(drone_x[i], 0.0, 1.5))]) for i in range(2)]


def test_who_closed_the_gap_is_the_one_whose_motion_made_it():
    assert gap_closer(*_pair((1.0, 0.99), (0.0, 0.0)), "ped7") == "drone"  # 1 m/s at a standing one
    assert gap_closer(*_pair((1.0, 1.0), (0.0, 0.015)), "ped7") == "person"  # walked into a hover
    assert gap_closer(*_pair((1.0, 1.002), (0.0, 0.015)), "ped7") == "person"  # drone backing off
    assert gap_closer(*_pair((1.0, 0.98), (0.0, -0.002)), "ped7") == "drone"  # person backing off
    # Unknown: the person absent from a frame, stamps that do not advance
    assert gap_closer(*_pair((1.0, 0.99), (0.0, 0.0)), "ped8") is None
    assert gap_closer(*_pair((1.0, 0.99), (0.0, 0.0), dt=0.0), "ped7") is None


def test_the_demo_report_says_which_breaches_the_drone_closed():
    rec = _Recorder()
    before, after = _pair((0.8, 0.45), (0.0, 0.0), dt=0.5)  # the drone flew 0.35 m in 0.5 s at ped7
    for f in (before, after):
        rec.on_mocap(_sample(encode(f)))
    for i, (state, d) in enumerate([("FOLLOW", 0.45), ("FOLLOW", 0.44), ("FOLLOW", 0.9)]):
        rec.on_tel(_sample(encode(_tel(i, state, d))))
    report = build_report(rec, rec.telemetry[0][0], rec.telemetry[0][0] + 1)
    assert [e["closed_by"] for e in report["floor_breaches"]] == ["drone"]
    assert report["breaches_drone_closed"] == 1
    assert ", the drone closing the gap" in verdict({**report, "daemon_exit": 0})[1][0]
    rec = _Recorder()
    for f in _pair((0.45, 0.45), (-0.35, 0.0), dt=0.5):  # ped7 walked into the hovering drone
        rec.on_mocap(_sample(encode(f)))
    rec.on_tel(_sample(encode(_tel(0, "FOLLOW", 0.45))))
    report = build_report(rec, rec.telemetry[0][0], rec.telemetry[0][0] + 1)
    assert [e["closed_by"] for e in report["floor_breaches"]] == ["person"]
    assert report["breaches_drone_closed"] == 0

# ============================================================================ the counter list
def test_the_list_holds_every_counter_of_the_runtime_and_the_tracker():
    from asfm.daemon.config import DaemonConfig
    from asfm.daemon.runtime import Daemon
    from asfm.daemon.tracker import DROP_REASONS, Counters, Tracker

    names = [c.name for c in cl.COUNTERS]
    assert len(names) == len(set(names)), "a counter listed twice"
    tracker = {c.name for c in cl.COUNTERS if c.origin == "tracker"}
    runtime = {c.name for c in cl.COUNTERS if c.origin == "runtime"}
    assert set(Counters().as_dict()) == tracker, "daemon/tracker.py Counters vs schemas/counters.py"
    assert set(Tracker().counters.as_dict()) == tracker
    # The runtime's dict, built without I/O (no session, no vehicle link: those start in run()).
    d = Daemon(DaemonConfig(), predictor=SimpleNamespace(dt_s=0.4, n_history=8), vehicle=object())
    assert set(d.counters) == runtime
    # ... and every key the runtime writes or reads by name is one of them (a key added later
    # with counters.get(...) or a new counters["..."] would be missed by the dict alone).
    used = set()
    for node in ast.walk(ast.parse((ROOT / "daemon" / "runtime.py").read_text())):
        target = None
        if isinstance(node, ast.Subscript):
            target, key = node.value, node.slice
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.args:
            target, key = node.func.value, node.args[0]
        if (isinstance(target, ast.Attribute) and target.attr == "counters"
                and isinstance(target.value, ast.Name) and target.value.id == "self"
                and isinstance(key, ast.Constant) and isinstance(key.value, str)):
            used.add(key.value)
    assert used and used <= runtime, sorted(used - runtime)
    # every reason the tracker drops a whole frame for is a frame drop (summed in dropped_frames)
    assert {f"dropped_{r}" for r in DROP_REASONS} <= {c.name for c in cl.COUNTERS if c.kind == "drop"}
    assert all(c.meaning and "\n" not in c.meaning for c in cl.COUNTERS)


def test_the_helpers_hide_nothing_received():
    got = {"ticks": 5, "glitches": 0, "dropped_seq_jump": 3, "new_counter": 1, "accepted": 4}
    assert cl.fault_counters(got) == {"dropped_seq_jump": 3, "glitches": 0, "new_counter": 1}
    assert cl.plain_counters(got) == {"ticks": 5, "accepted": 4}
    assert set(cl.fault_counters(got)) | set(cl.plain_counters(got)) == set(got)
    assert list(cl.ordered(got)) == ["ticks", "accepted", "dropped_seq_jump", "glitches", "new_counter"]
    assert cl.dropped_frames({"dropped_old": 2, "decode_errors": 1, "glitches": 9, "resyncs": 1}) == 3


def test_ctl_status_prints_every_counter_and_the_faults_not_at_zero():
    from asfm.cli.ctl_cmd import status_json
    from asfm.schemas import DaemonStatus

    got = {**{c.name: 0 for c in cl.COUNTERS}, "dropped_seq_jump": 100, "glitches": 311, "unlisted": 1}
    out = status_json(DaemonStatus(site="lab", drone="drone1", state="FOLLOW", counters=got))
    assert out["counters"] == got and list(out["counters"])[:2] == ["ticks", "setpoints"]
    assert out["faults"] == {"dropped_seq_jump": 100, "glitches": 311, "unlisted": 1}
    assert out["state"] == "FOLLOW" and out["drone"] == "drone1"


def test_the_counter_list_imports_nothing_of_ours():
    """Floor 1: any floor can use the list, and it pulls nothing in."""
    tree = ast.parse((ROOT / "schemas" / "counters.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            assert node.level == 0 and not (node.module or "").startswith("asfm"), ast.dump(node)
        elif isinstance(node, ast.Import):
            assert not any(a.name.startswith("asfm") for a in node.names)

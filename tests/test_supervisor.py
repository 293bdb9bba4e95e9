"""Supervisor transitions, each trigger driven by crafted facts."""

import math

import msgspec
import pytest

from asfm.daemon.config import SupervisorSection
from asfm.daemon.supervisor import Facts, Supervisor

CFG = SupervisorSection(human_timeout_s=0.5, human_land_timeout_s=5.0, drone_timeout_s=0.3,
                        drone_land_timeout_s=2.0, battery_land_pct=20.0)


def ok(now=0.0, **kw) -> Facts:
    base = dict(now_s=now, human_age_s=0.01, drone_age_s=0.01, vehicle_connected=True, guided=True,
                armed=True, in_air=True, battery_pct=90.0)
    base.update(kw)
    return Facts(**base)


def following() -> Supervisor:
    s = Supervisor(CFG)
    assert s.request("takeoff", ok(in_air=False, armed=False))[0]
    assert s.state == "TAKEOFF"
    s.takeoff_done(1.0)
    assert s.state == "FOLLOW"
    return s


def test_takeoff_refused_without_tracking_or_vehicle():
    s = Supervisor(CFG)
    refused = s.request("takeoff", ok(in_air=False, human_age_s=math.inf))
    assert refused == (False, "human and drone must both be tracked")
    assert s.request("takeoff", ok(in_air=False, vehicle_connected=False))[0] is False
    assert s.state == "IDLE"


def test_takeoff_refused_only_for_an_armed_vehicle_in_the_air():
    s = Supervisor(CFG)
    assert s.request("takeoff", ok()) == (False, "vehicle already in the air: use follow")
    assert s.state == "IDLE"
    # Just landed: the heartbeat says disarmed, the landed state still says landing.
    assert s.request("takeoff", ok(armed=False, guided=False))[0]
    assert s.state == "TAKEOFF"


def test_human_lost_holds_then_lands_and_recovers_in_between():
    s = following()
    s.update(ok(2.0, human_age_s=0.6))
    assert (s.state, s.reason) == ("HOLD", "human not seen for 0.5 s")
    s.update(ok(2.1, human_age_s=0.01))
    assert s.state == "FOLLOW" and s.reason == "tracking restored"
    s.update(ok(3.0, human_age_s=5.0))
    assert s.state == "LANDING"
    s.landed(4.0)
    assert s.state == "LANDED"


def test_drone_pose_stale_holds_then_lands():
    s = following()
    s.update(ok(2.0, drone_age_s=0.35))
    assert s.state == "HOLD" and "drone pose stale" in s.reason
    s.update(ok(3.0, drone_age_s=2.5))
    assert s.state == "LANDING" and "2 s" in s.reason


def test_outside_geofence_holds_and_returns_to_follow_inside():
    s = following()
    s.update(ok(2.0, fence_outside=True))
    assert s.state == "HOLD" and "geofence" in s.reason
    s.update(ok(2.5))
    assert s.state == "FOLLOW"


def test_link_back_lands_a_vehicle_still_in_the_air_and_says_what_it_did():
    s = following()
    s.update(ok(2.0, vehicle_connected=False))
    assert s.state == "FAILSAFE" and not s.streaming
    report = "after 10.2 s: AUTO.LOITER, armed, in_air, drifted 2.9 m, now 1.8 m high"
    s.update(ok(12.2, link_report=report))
    assert (s.state, s.reason) == ("LANDING", f"vehicle link back ({report}): landing")
    # its own failsafe landed it meanwhile: LANDED, nothing to command
    s = following()
    s.link_lost(2.0)
    s.update(ok(5.0, in_air=False, armed=False, link_report="after 3.0 s: AUTO.LAND, disarmed, on_ground"))
    assert s.state == "LANDED" and s.reason.endswith("on the ground, disarmed")
    # link_back_action = hold: held there until an operator says follow
    s = Supervisor(SupervisorSection(**{**msgspec.structs.asdict(CFG), "link_back_action": "hold"}))
    assert s.request("takeoff", ok(in_air=False, armed=False))[0]
    s.takeoff_done(1.0)
    s.link_lost(2.0)
    s.update(ok(3.0))
    assert s.state == "HOLD" and s.reason.endswith("holding until an operator says follow")
    s.update(ok(3.5))
    assert s.state == "HOLD"
    assert s.request("follow", ok(4.0))[0]
    s.update(ok(4.1))
    assert s.state == "FOLLOW"


def test_link_lost_with_link_back_wait_is_failsafe_until_operator_resume():
    cfg = SupervisorSection(**{**msgspec.structs.asdict(CFG), "link_back_action": "wait"})
    s = Supervisor(cfg)
    assert s.request("takeoff", ok(in_air=False, armed=False))[0]
    s.takeoff_done(1.0)
    s.update(ok(2.0, vehicle_connected=False))
    s.update(ok(3.0))  # link back: still FAILSAFE, nobody asked, and it says so once
    assert s.state == "FAILSAFE" and "waiting for an operator" in s.reason
    n = len(s.history)
    s.update(ok(3.1))
    assert s.state == "FAILSAFE" and len(s.history) == n
    s2 = Supervisor(cfg)
    assert s2.request("takeoff", ok(in_air=False, armed=False))[0]
    s2.takeoff_done(1.0)
    s2.link_lost(2.0)
    assert s2.state == "FAILSAFE"
    accepted, _ = s2.request("resume", ok(4.0))
    assert accepted and s2.state == "HOLD"
    s2.update(ok(4.1))
    assert s2.state == "FOLLOW"


@pytest.mark.parametrize("action", ["land", "hold", "wait"])
def test_link_back_goes_on_with_an_interrupted_landing_or_a_low_battery_whatever_the_action(action):
    cfg = SupervisorSection(**{**msgspec.structs.asdict(CFG), "link_back_action": action})
    # the link falls silent during a landing: back, the landing goes on
    s = Supervisor(cfg)
    assert s.request("takeoff", ok(in_air=False, armed=False))[0]
    s.takeoff_done(1.0)
    s.update(ok(2.0, battery_pct=15.0))
    assert s.state == "LANDING"
    s.update(ok(2.5, battery_pct=15.0, vehicle_connected=False))
    assert s.state == "FAILSAFE"
    s.update(ok(3.5, battery_pct=25.0, link_report="after 1.0 s: AUTO.LOITER, armed, in_air"))
    assert s.state == "LANDING" and s.reason.endswith("landing (the landing it interrupted)"), s.reason
    # the link lost while following, back with a battery too low to wait on anyone
    s = Supervisor(cfg)
    assert s.request("takeoff", ok(in_air=False, armed=False))[0]
    s.takeoff_done(1.0)
    s.link_lost(2.0)
    s.update(ok(3.0, battery_pct=12.0))
    assert s.state == "LANDING" and s.reason.endswith("landing (battery low (12% < 20%))"), s.reason
    # otherwise the action decides (a loss during FOLLOW, the battery fine)
    s = Supervisor(cfg)
    assert s.request("takeoff", ok(in_air=False, armed=False))[0]
    s.takeoff_done(1.0)
    s.link_lost(2.0)
    s.update(ok(3.0))
    assert s.state == {"land": "LANDING", "hold": "HOLD", "wait": "FAILSAFE"}[action]


def test_low_battery_lands():
    s = following()
    s.update(ok(2.0, battery_pct=15.0))
    assert s.state == "LANDING" and "battery low (15% < 20%)" == s.reason


def test_pilot_takeover_stops_commanding_until_asked():
    s = following()
    s.pilot_takeover("POSCTL", 2.0)
    assert s.state == "IDLE" and not s.streaming and "now POSCTL" in s.reason
    s.update(ok(2.5, guided=False))
    assert s.state == "IDLE"
    assert s.request("follow", ok(3.0, guided=False))[0]
    assert s.state == "HOLD"
    s.update(ok(3.1, guided=False))  # not guided yet: keep holding while the runtime re-enters
    assert s.state == "HOLD"
    s.update(ok(3.5, guided=True))
    assert s.state == "FOLLOW"


def test_operator_hold_is_sticky_and_land_works_from_hold():
    s = following()
    assert s.request("hold", ok(2.0))[0]
    s.update(ok(2.1))
    assert s.state == "HOLD"
    assert s.request("land", ok(2.2))[0]
    assert s.state == "LANDING"


def test_every_transition_recorded_with_reason():
    seen = []
    s = Supervisor(CFG, on_transition=seen.append)
    s.request("takeoff", ok(in_air=False))
    s.takeoff_done(1.0)
    s.update(ok(2.0, human_age_s=1.0))
    assert [(t.from_state, t.to_state) for t in seen] == [("IDLE", "TAKEOFF"), ("TAKEOFF", "FOLLOW"),
                                                            ("FOLLOW", "HOLD")]
    assert all(t.reason for t in seen)
    assert [t.seq for t in seen] == [0, 1, 2]


@pytest.mark.parametrize("cmd", ["dance", ""])
def test_unknown_command_refused(cmd):
    s = Supervisor(CFG)
    accepted, msg = s.request(cmd, ok())
    assert not accepted and "unknown command" in msg


# ---------------------------------------------------------------- replies say what will happen


def failsafe() -> Supervisor:
    s = following()
    s.update(ok(2.0, vehicle_connected=False))
    assert s.state == "FAILSAFE"
    return s


def test_land_during_failsafe_is_queued_and_carried_out_when_the_link_returns():
    s = failsafe()
    accepted, msg = s.request("land", ok(2.1, vehicle_connected=False))
    assert accepted and msg.startswith("queued")
    s.update(ok(2.2, vehicle_connected=False))
    assert s.state == "FAILSAFE"  # still nothing to send it on; not a LANDING that bounces back
    s.update(ok(3.0))  # link back, still flying
    assert (s.state, s.reason) == ("LANDING", "operator: land (queued during FAILSAFE; link back)")


def test_queued_land_with_the_vehicle_down_already_ends_landed():
    s = failsafe()
    s.request("land", ok(2.1, vehicle_connected=False))
    s.update(ok(3.0, armed=False, in_air=False))
    assert s.state == "LANDED"


def test_resume_looks_at_the_real_vehicle():
    s = failsafe()  # the autopilot rebooted: on the ground, disarmed
    accepted, msg = s.request("resume", ok(3.0, armed=False, in_air=False, guided=False))
    assert accepted and "disarmed" in msg and s.state == "LANDED"
    s = failsafe()
    accepted, msg = s.request("resume", ok(3.0, armed=True, in_air=False))
    assert accepted and s.state == "LANDING"
    s = failsafe()
    assert s.request("resume", ok(3.0))[0] and s.state == "HOLD"  # in the air: hold, then follow


def test_a_disarmed_vehicle_is_not_commanded():
    s = following()
    s.update(ok(2.0, armed=False, in_air=False))
    assert s.state == "LANDED" and not s.streaming


def test_a_failed_tick_holds_and_repeated_failures_end_in_failsafe():
    s = following()
    s.tick_failed("ZeroDivisionError: float division by zero", 2.0)
    assert (s.state, s.reason) == ("HOLD", "control tick failed: ZeroDivisionError: float division by zero")
    s.update(ok(2.5))
    assert s.state == "HOLD"  # not straight back into the code that failed
    s.update(ok(3.1))
    assert s.state == "FOLLOW"
    for k in range(4):
        s.tick_failed("boom", 3.2 + 0.1 * k)
    assert s.state == "FAILSAFE" and "repeatedly" in s.reason


def test_stale_reasons_name_the_cause():
    s = following()
    s.update(ok(2.0, drone_age_s=0.4, drone_cause="mocap frames rejected: stamp far from the receive clock"))
    assert s.reason == "drone pose stale for 0.3 s (mocap frames rejected: stamp far from the receive clock)"


def test_leaving_the_fence_during_takeoff_holds():
    s = Supervisor(CFG)
    s.request("takeoff", ok(in_air=False, armed=False))
    s.update(ok(1.0, fence_outside=True))
    assert (s.state, s.reason) == ("HOLD", "left the geofence during take-off: returning")


def test_two_streams_on_one_mocap_source_hold_with_the_alarm_and_follow_once_it_clears():
    s = following()
    alarm = "mocap source 'optitrack' claimed by two streams: a second publisher 'b/6' beside 'a/6'"
    s.update(ok(2.0, mocap_alarm=alarm))
    assert (s.state, s.reason) == ("HOLD", f"mocap alarm: {alarm}")
    assert s.history[-1].to_state == "HOLD" and "claimed by two streams" in s.history[-1].reason
    s.update(ok(2.5, mocap_alarm=alarm))
    assert s.state == "HOLD"
    s.update(ok(3.0))
    assert (s.state, s.reason) == ("FOLLOW", "tracking restored")


def test_holding_for_one_cause_whose_figures_change_is_one_transition():
    """A stale pose's reason carries its age; ten ticks a second must not be ten transitions."""
    s = following()
    n = len(s.history)
    for k in range(20):
        s.update(ok(2.0 + k / 10, drone_age_s=0.35, drone_cause=f"no mocap frame for {0.4 + k / 10:.1f} s"))
    assert s.state == "HOLD" and len(s.history) == n + 1
    assert s.reason == "drone pose stale for 0.3 s (no mocap frame for 2.3 s)"  # the reason is current
    s.update(ok(4.1, human_age_s=0.6))  # another cause: a transition of its own
    assert len(s.history) == n + 2 and s.history[-1].reason.startswith("human not seen")

"""The control loop against a rigid-arm bus double: timing figures, requests, faults, safe stop."""
import threading

import numpy as np
import pytest

from beltarmd.control.controller import Controller
from beltarmd.control.supervisor import GoalSupervisor
from beltarmd.control.operating_modes import Mode
from beltarmd.daemon.loop import ControlLoop
from beltarmd.daemon.realtime import LatencyHistogram
from beltarmd.io.zenoh_interface import decode_state
from daemon_fakes import RigidArmBus


def test_histogram_percentiles_match_numpy():
    rng = np.random.default_rng(0)
    samples = rng.gamma(2.0, 20.0, 20000)
    h = LatencyHistogram()
    for s in samples:
        h.add(float(s))
    for p in (50, 99, 99.9):   # the sample of that rank lies in the 1 us bin whose upper edge is returned
        exact = np.percentile(samples, p, method="inverted_cdf")
        assert h.percentile(p) - 1.0 <= exact <= h.percentile(p)
    assert h.percentiles((50, 99, 99.9)) == [h.percentile(p) for p in (50, 99, 99.9)]   # one pass, the same
    assert LatencyHistogram().percentiles((50, 99)) == [0.0, 0.0]
    assert h.max_us == samples.max() and h.n == len(samples)
    h.add(1e6)                                   # beyond the last bin: the max is exact
    assert h.percentile(100) == 1e6


@pytest.fixture
def loop(arm):
    controller = Controller(arm)
    bus = RigidArmBus(arm)
    published = []
    lp = ControlLoop(GoalSupervisor(controller), bus, rate_hz=1000.0, publish=published.append, state_decimation=10)
    lp.published = published
    # this loop runs in a test thread without SCHED_FIFO: on a busy machine it misses deadlines in a row,
    # which these tests are not about (the overrun streak has its campaign scenario, cpu_contention)
    lp.faults.overrun_limit = 10 ** 9
    return lp


def run_in_thread(loop, max_ticks):
    t = threading.Thread(target=loop.run, kwargs={"max_ticks": max_ticks})
    t.start()
    return t


def test_enable_goto_reached_and_state_published(loop):
    t = run_in_thread(loop, 1500)
    assert loop.post("goto", {"joint_angle": [0.2, 0, 0, 0]}, timeout_s=1.0)["reason"].startswith("the arm is DISABLED")
    assert loop.post("enable")["mode"] == "HOLD"
    bad = loop.post("goto", {"joint_angle": [0.2, float("nan"), 0, 0]})
    assert not bad["ok"] and "joint 2 is nan" in bad["reason"]
    assert loop.controller.mode is Mode.HOLD                      # refused: nothing applied
    reply = loop.post("goto", {"joint_angle": [0.3, -0.4, 0.5, 0.2]})
    assert reply["ok"] and reply["duration_s"] > 0
    t.join(10)
    goal = loop.supervisor.goal
    assert goal.state == "reached", goal
    np.testing.assert_allclose(loop.bus.q, [0.3, -0.4, 0.5, 0.2], atol=0.01)
    assert loop.stats.ticks == 1500 and loop.stats.jitter.n == 1500
    assert loop.bus.frames["enable"] == 1
    assert len(loop.published) == 150                           # decimation 10
    first, last = decode_state(loop.published[0]), decode_state(loop.published[-1])
    assert last["seq"] - first["seq"] == 149 and last["mode"] == "HOLD"
    np.testing.assert_allclose(last["joint_angle"], loop.bus.q, atol=0.01)


def test_silent_motor_faults_then_damps_and_disables(loop):
    t = run_in_thread(loop, 900)
    loop.post("enable")
    loop.bus.silent = {2}
    t.join(10)
    c = loop.controller
    assert c.mode is Mode.FAULT and "motor m3: no reply" in c.mode_machine.faults[0]
    assert not c.motors_on and loop.bus.frames["disable"] == 1     # damping over: motors off


def test_safe_stop_decelerates_holds_and_disables(loop):
    t = run_in_thread(loop, 5000)
    loop.post("enable")
    loop.post("goto", {"joint_angle": [1.0, 0.0, 0.0, 0.0]})
    threading.Event().wait(0.15)                 # mid-move
    loop.request_stop()
    t.join(5)
    assert loop.stopped_cleanly and loop.stats.ticks < 5000
    c = loop.controller
    assert c.mode is Mode.DISABLED and loop.bus.frames["disable"] == 1
    assert loop.supervisor.goal.state == "aborted"
    assert np.all(np.abs(loop.bus.v) < 0.5)       # it was brought to rest before the motors went off


def test_request_to_a_stopped_loop_times_out_and_is_never_applied(loop):
    reply = loop.post("enable", timeout_s=0.05)
    assert not reply["ok"] and "did not answer" in reply["reason"]
    run_in_thread(loop, 20).join(5)
    assert loop.controller.mode is Mode.DISABLED    # the cancelled request was dropped


def test_a_vanished_client_stops_its_motion_and_goals_are_rate_limited(loop):
    t = run_in_thread(loop, 1500)
    loop.post("enable")
    assert loop.post("goto", {"joint_angle": [1.0, 0.0, 0.0, 0.0], "client": "c1", "deadman": True})["ok"]
    too_soon = loop.post("goto", {"joint_angle": [0.5, 0.0, 0.0, 0.0], "client": "c1"})
    assert not too_soon["ok"] and "too many goals" in too_soon["reason"]
    threading.Event().wait(0.1)
    loop.post("client_gone", {"client": "someone else"})
    assert loop.supervisor.goal.state == "moving"
    loop.post("client_gone", {"client": "c1"})
    c, goal = loop.controller, loop.supervisor.goal
    assert goal.state == "aborted" and "client c1 is gone" in goal.reason
    t.join(10)
    assert c.mode is Mode.HOLD and abs(loop.bus.q[0] - 1.0) > 0.1    # stopped on the way, holding there


def test_each_part_of_the_daemon_runs_its_named_distance_below_the_loop():
    """The SCHED_FIFO priorities under the loop's: the simulated motors just under it, then the control
    process's other threads; none where the loop has none, never below 1."""
    from beltarmd.daemon.realtime import HELPERS_BELOW_LOOP, SIM_BELOW_LOOP, below_loop
    assert [below_loop(80, by) for by in (SIM_BELOW_LOOP, HELPERS_BELOW_LOOP)] == [79, 70]
    assert below_loop(0, HELPERS_BELOW_LOOP) == 0 and below_loop(1, SIM_BELOW_LOOP) == 0
    assert below_loop(5, HELPERS_BELOW_LOOP) == 1




def test_the_control_process_threads_go_onto_the_loops_core_but_the_kept_one_and_their_children_follow():
    """The threads beside the loop (they share its GIL) go to its core; the loop's own thread and the kept
    one (the reader, which answers estops) stay where they are; a thread started later by a moved one
    follows. In a process of its own: the test runner's threads stay where they are."""
    import json
    import subprocess
    import sys
    script = """
import json, os, threading
from pathlib import Path
from beltarmd.daemon.realtime import name_this_thread, threads_onto_core
allowed = sorted(os.sched_getaffinity(0))
core = allowed[-1]
release, named, children = threading.Event(), threading.Barrier(4), []
def child():
    children.append(sorted(os.sched_getaffinity(0)))
def helper():
    name_this_thread("beltarm-test")
    named.wait()
    release.wait()
    t = threading.Thread(target=child)
    t.start()
    t.join()
helpers = [threading.Thread(target=helper) for _ in range(3)]
for t in helpers:
    t.start()
named.wait()
threads_onto_core(core, keep=(helpers[2].native_id,))
cpus = [sorted(os.sched_getaffinity(t.native_id)) for t in helpers]
names = [Path(f"/proc/self/task/{t.native_id}/comm").read_text().strip() for t in helpers]
release.set()
for t in helpers:
    t.join()
print(json.dumps({"allowed": allowed, "core": core, "cpus": cpus, "names": names,
                  "caller": sorted(os.sched_getaffinity(0)), "children": sorted(children)}))
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    if len(r["allowed"]) < 2:
        pytest.skip("one core: every thread is on the loop's already")
    core, allowed = r["core"], r["allowed"]
    assert r["cpus"] == [[core], [core], allowed]          # the kept one untouched
    assert r["caller"] == allowed                          # the calling thread (the loop's) untouched
    assert r["children"] == sorted([[core], [core], allowed])   # started later: where their starter is
    assert r["names"] == ["beltarm-test"] * 3

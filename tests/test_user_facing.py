"""What a user sees is true: the command line's help, refusals and exit codes, the client's waits, the
watch summary, and code nobody calls removed."""
from __future__ import annotations

from beltarmd.control.controller import Controller
from beltarmd.control.tracking import TrajectoryTracker
from beltarmd.daemon.loop import LoopStats


def test_dead_code_is_gone():
    assert not hasattr(Controller, "wants_truth")
    assert not hasattr(Controller, "step")
    assert not hasattr(LoopStats, "reset")
    assert not hasattr(TrajectoryTracker, "start_angle") and not hasattr(TrajectoryTracker, "start_velocity")


def test_plan_has_one_torque_limit_option(capsys):
    import json

    import pytest

    from beltarmd.cli.beltarm import main as beltarm
    base = ["plan", "--space", "actuation", "--qf", "0.2", "1.7", "0.1", "0", "--tf", "0.2", "--dt", "0.005",
            "--payload", "0", "--quiet", "--json"]
    assert beltarm(base + ["--torque-limit", "2.5"]) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["max_motor_torque_Nm"] <= 2.5 + 1e-9
    assert beltarm(base + ["--torque-limit", "off"]) == 0
    assert beltarm(base + ["--torque-limits", "off"]) == 0             # the former spelling still works
    capsys.readouterr()
    with pytest.raises(SystemExit):
        beltarm(base + ["--torque-limit", "-1"])
    assert "must be > 0" in capsys.readouterr().err
    help_text = _help(beltarm, ["plan"])
    assert "--torque-limit NM|motors|off" in help_text and "--torque-limits" not in help_text


def _help(main, argv) -> str:
    import contextlib
    import io

    import pytest
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        main(argv + ["--help"])
    return out.getvalue()


def test_plot_title_names_only_the_curves_drawn():
    import dataclasses

    import numpy as np

    from beltarmd.cli.cmd_plot import RunData, angles_title
    t = np.arange(10) * 1e-3
    d = RunData(title="", time=t, structure_matrix=np.eye(4), torque_limits_Nm=np.full(4, 6.0),
                joint_angle_ref=np.zeros((10, 4)), joint_angle=np.zeros((10, 4)), truth_time=None,
                joint_angle_true=None, motor_torque_cmd=np.zeros((10, 4)), motor_torque=None,
                motor_velocity=np.zeros((10, 4)), mode=np.zeros(10, int), reference_lead_s=1e-3)
    assert angles_title(d) == "joint angles: planned (wide), measured (thin)"        # no truth: not promised
    assert "true (dotted)" in angles_title(dataclasses.replace(d, truth_time=t, joint_angle_true=np.zeros((10, 4))))
    assert angles_title(dataclasses.replace(d, joint_angle=None)) == "joint angles: planned (wide)"


def test_help_texts_read_as_written():
    from beltarmd.cli.beltarmctl import main as beltarmctl
    from beltarmd.daemon.main import build_parser
    ctl = " ".join(_help(beltarmctl, ["status"]).split())
    assert "the this" not in ctl and "this client's certificate" in ctl and "the root CA certificate" in ctl
    daemon = " ".join(build_parser().format_help().split())
    assert "``" not in daemon and "beltarmd: the controller daemon" in daemon


# ---------------------------------------------------------------------- a daemon that answers late
import socket as _socket

import pytest as _pytest


def _free_endpoint() -> str:
    with _socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


class LateDaemon:
    """A DaemonServer whose ``answer`` is the daemon's (LastCommands around a stand-in): ``late`` names the
    queries it answers only once the client has given up on them (when the client's next query comes), and
    ``never`` those it does not answer at all; ``drop_polls`` goal queries (a wait's polls) go unanswered first;
    ``unknown`` those the gateway answers at once as the control process not answering in time, the control
    process answering them when the next query comes."""

    def __init__(self, config, late=(), never=(), drop_polls=0, replies=None, unknown=()):
        from beltarmd.daemon.replies import LastCommands
        from beltarmd.io.zenoh_interface import DaemonServer
        self.late, self.never, self.drop_polls, self.unknown = set(late), set(never), drop_polls, set(unknown)
        self.replies = replies or {}
        self.held = []                       # (name, args, respond, answered at query #) held
        self.hold_for = 1
        self.asked = []
        self.unanswered = []
        kept = LastCommands()
        self.answer = lambda name, args, received_s: kept.answered(args.get("client"), name,
                                                                   self._answer(name, args, received_s))
        self.endpoint = _free_endpoint()
        self.gateway = DaemonServer(config, self._on_query, listen=[self.endpoint])

    def _answer(self, name, args, received_s):
        reply = self.replies.get(name, {"ok": True})
        return reply(args) if callable(reply) else dict(reply)

    def _on_query(self, name, args, respond):
        self.asked.append((name, args))
        held = [h for h in self.held if h[3] <= len(self.asked)]
        self.held = [h for h in self.held if h[3] > len(self.asked)]
        for h_name, h_args, h_respond, _ in held:      # the client gave up on these: answer them now
            h_respond(self.answer(h_name, h_args, 0.0))
        if name in self.never:
            self.unanswered.append(respond)             # kept: a query dropped is finalized without reply
            return
        if name == "goal" and self.drop_polls > 0:
            self.drop_polls -= 1
            self.unanswered.append(respond)
            return
        if name in self.unknown:                        # as daemon.gateway's Forwarder.expire answers
            respond({"ok": False, "outcome": "unknown",
                     "reason": f"{name}: the control process did not answer within 10 s; whether it was applied is unknown"})
            self.held.append((name, args, lambda reply: None, len(self.asked) + 1))
            return
        if name in self.late:                           # answered when the hold_for-th query after it comes
            self.held.append((name, args, respond, len(self.asked) + self.hold_for))
            return
        respond(self.answer(name, args, 0.0))

    def close(self):
        self.gateway.close()


@_pytest.fixture
def late_daemon(config):
    made = []

    def make(**kwargs):
        made.append(LateDaemon(config, **kwargs))
        return made[-1]
    yield make
    for d in made:
        d.close()


FAULT_REFUSAL = {"ok": False, "reason": "the arm is in FAULT: reset, then enable"}


def test_a_late_refusal_is_reported_with_the_daemons_reason_and_exit_1(late_daemon, capsys):
    from beltarmd.cli.beltarmctl import main as beltarmctl
    d = late_daemon(late={"run"}, replies={"run": FAULT_REFUSAL})
    code = beltarmctl(["--connect", d.endpoint, "--query-timeout", "0.5", "run", "paper_joint", "--wait"])
    err = capsys.readouterr().err
    assert code == 1, err
    assert "refused: the arm is in FAULT: reset, then enable" in err and "Timeout" not in err


def test_a_late_refusal_raises_refused_from_the_client(late_daemon, config):
    from beltarmd.client import Client, Refused
    d = late_daemon(late={"goto"}, replies={"goto": FAULT_REFUSAL})
    with Client(d.endpoint, arm_id=config.arm_id, timeout_s=0.5) as client:
        with _pytest.raises(Refused, match="FAULT: reset, then enable") as caught:
            client.goto([0.1, 0.2, 0.3, 0.4])
        assert caught.value.reply["late"] is True
        # a second late command of the same name is not answered by the first one's record
        d.replies["goto"] = {"ok": True, "goal_id": 3, "duration_s": 0.1}
        assert client.goto([0.1, 0.2, 0.3, 0.4])["goal_id"] == 3
        # nor a late one after one answered in time: the daemon's record of that one is not taken for it
        d.late.discard("goto")
        assert client.goto([0.1, 0.2, 0.3, 0.4])["goal_id"] == 3           # in time: n = 3 at the daemon
        d.late.add("goto")
        d.hold_for = 2                                      # the first status poll still sees goal 3's record
        d.replies["goto"] = {"ok": True, "goal_id": 4, "duration_s": 0.1}
        assert client.goto([0.1, 0.2, 0.3, 0.4])["goal_id"] == 4


def test_a_command_the_gateway_gave_up_on_is_read_back_once_the_control_process_answers(late_daemon, config):
    """The gateway answers a command its control process left unanswered as ``"outcome": "unknown"``; the
    client then reads the control process's own answer back (``status``'s ``last_command``), late."""
    from beltarmd.client import Client
    d = late_daemon(unknown={"run"}, replies={"run": {"ok": True, "goal_id": 5, "duration_s": 1.0}})
    with Client(d.endpoint, arm_id=config.arm_id, timeout_s=0.5) as client:
        reply = client.command("run", trajectory="paper_joint")
        assert reply["ok"] and reply["goal_id"] == 5 and reply["late"] is True
        d.unknown.clear()                                  # answered in time again: counted in step
        d.replies["run"] = {"ok": True, "goal_id": 6, "duration_s": 1.0}
        assert client.command("run", trajectory="paper_joint")["goal_id"] == 6


def test_no_answer_at_all_says_so_and_exits_1_not_2(late_daemon, capsys):
    from beltarmd.cli.beltarmctl import main as beltarmctl
    d = late_daemon(never={"reset"})
    code = beltarmctl(["--connect", d.endpoint, "--query-timeout", "0.3", "reset"])
    err = capsys.readouterr().err
    assert code == 1, err
    assert "reset: the daemon did not answer within 0.3 s; whether it was applied is unknown" in err
    assert "Timeout" not in err


def test_a_wait_survives_a_slow_goal_poll(late_daemon, config):
    from beltarmd.client import Client
    goal = {"id": 7, "kind": "goto", "state": "reached", "target": [0.1, 0.2, 0.3, 0.4]}
    d = late_daemon(replies={"goto": {"ok": True, "goal_id": 7, "duration_s": 0.1},
                             "goal": {"ok": True, "goal": goal}})
    with Client(d.endpoint, arm_id=config.arm_id, timeout_s=0.3) as client:
        d.drop_polls = 1                                      # the first poll gets no answer in time
        done = client.goto([0.1, 0.2, 0.3, 0.4], wait=True, timeout_s=30)
        assert done["state"] == "reached" and not done["timed_out"]
        d.drop_polls = 3                                      # several slow polls in a row: polled on
        done = client.wait_goal(7, timeout_s=30)
        assert done["state"] == "reached"
        assert [name for name, _ in d.asked].count("goal") >= 6


def test_last_commands_are_kept_per_client_and_bounded():
    from beltarmd.daemon.replies import LastCommands
    kept = LastCommands(max_clients=2)
    def answer(name, args, received_s):
        return kept.answered(args.get("client"), name, {"ok": name != "run", "reason": "no"})
    answer("run", {"client": "a"}, 0.0)
    answer("enable", {"client": "a"}, 0.0)
    assert answer("status", {"client": "a"}, 0.0)["last_command"] == {"n": 2, "name": "enable",
                                                                       "reply": {"ok": True, "reason": "no"}}
    assert "last_command" not in answer("status", {}, 0.0)            # no id: nothing to tell
    answer("reset", {"client": "b"}, 0.0)
    answer("reset", {"client": "c"}, 0.0)                              # a is the least recently heard: gone
    assert "last_command" not in answer("status", {"client": "a"}, 0.0)
    assert answer("status", {"client": "c"}, 0.0)["last_command"]["n"] == 1


# ---------------------------------------------------------------------- watch
def _state(seq, stamp_ns):
    import numpy as np

    from beltarmd.control.record import STATE_DTYPE, STATE_VERSION
    rec = np.zeros(1, STATE_DTYPE)
    rec["version"], rec["stamp_ns"], rec["seq"], rec["mode"] = STATE_VERSION, stamp_ns, seq, 1
    return rec.tobytes()


def test_watch_counts_every_message_and_shows_the_newest(late_daemon, config):
    import time

    from beltarmd.client import Client
    d = late_daemon()
    with Client(d.endpoint, arm_id=config.arm_id, timeout_s=1.0, liveliness=False) as client:
        stream = client.newest_states(seconds=None)
        time.sleep(0.3)                                       # the subscriber reaches the daemon's session
        seqs = [s for s in range(1, 102) if s != 50]          # one lost on the way: a gap
        for s in seqs:
            d.gateway.publish(_state(s, 10**9 + s * 10**6))      # stamped 1 ms apart (the arm's clock)
        deadline = time.monotonic() + 10
        while stream.messages < len(seqs) and time.monotonic() < deadline:
            time.sleep(0.01)
        state = next(iter(stream))                            # a reader that was away: the newest, not the first
        stream.close()
    assert state["seq"] == 101
    s = stream.summary()
    assert s["messages"] == 100 and s["gaps"] == 1 and s["skipped"] == 99
    assert s["span_s"] == _pytest.approx(0.1) and s["rate_hz"] == _pytest.approx(990.0)   # the arm's stamps


def test_watch_refuses_a_negative_duration(capsys):
    from beltarmd.cli.beltarmctl import main as beltarmctl
    for argv, words in ((["watch", "--seconds", "-1"], "--seconds: must be > 0"),
                        (["watch", "--seconds", "0"], "--seconds: must be > 0"),
                        (["watch", "--print-rate", "-5"], "--print-rate: must be >= 0")):
        with _pytest.raises(SystemExit) as caught:
            beltarmctl(argv)
        assert caught.value.code == 2 and words in capsys.readouterr().err


def test_the_joint_count_is_defined_once():
    import re
    from pathlib import Path

    import beltarmd
    from beltarmd import joints
    from beltarmd.control import goals, record
    from beltarmd.daemon import recorder
    from beltarmd.description import config, urdf
    from beltarmd.planning import compliant_dynamics, library
    root = Path(beltarmd.__file__).parent
    # the simulator, the plant and the emulated CAN interface are another part's to change
    theirs = ("sim/", "plant/", "io/can/unixcan.py")
    defined = [f"{p.relative_to(root)}:{i}" for p in root.rglob("*.py")
               if p.name != "joints.py" and not str(p.relative_to(root)).startswith(theirs)
               for i, line in enumerate(p.read_text().splitlines(), 1)
               if re.match(r"(N_JOINTS|N|NQ|N_MOTORS)\s*=\s*4\b", line)]
    assert defined == []
    assert {config.N_JOINTS, urdf.N_JOINTS, goals.N_JOINTS, library.N_JOINTS, recorder.N, record.N_MOTORS,
            compliant_dynamics.NQ} == {joints.N_JOINTS}


def test_no_tracker_numbers_in_code():
    import re
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    found = [f"{p.relative_to(root)}:{i}" for d in ("beltarmd", "tools") for p in (root / d).rglob("*")
             if p.is_file() and p.suffix in ("", ".py", ".c", ".h", ".sh") and "__pycache__" not in p.parts
             for i, line in enumerate(p.read_text(errors="replace").splitlines(), 1)
             if re.search(r"\bissue [0-9]", line)]
    assert found == []


def test_the_readme_names_the_keys_the_code_has(config):
    import re
    from pathlib import Path
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    for section, key in re.findall(r"`(control|safety|planning|zenoh)\.([a-z_0-9]+)`", readme):
        assert hasattr(getattr(config, section), key), f"README names {section}.{key}, which the configuration does not have"
    assert "control.max_velocity_rad_s" in readme and "safety.enable_wait_s" in readme
    python = readme.split("```python", 1)[1].split("```", 1)[0]
    assert 'done["state"] != "reached"' in python and 'run["state"] != "done"' in python   # the end is checked


def test_goto_tool_help_names_the_frame_and_the_reach():
    from beltarmd.cli.beltarmctl import main as beltarmctl
    text = " ".join(_help(beltarmctl, ["goto"]).split())
    assert "robot.tool_frame in the URDF's base frame" in text and "reach" in text


def test_a_wait_survives_a_rate_limited_poll_and_the_poll_carries_the_client_id(late_daemon, config):
    from beltarmd.client import Client
    goal = {"id": 7, "kind": "goto", "state": "reached", "target": [0.1, 0.2, 0.3, 0.4]}
    polls = []

    def poll(args):
        polls.append(args)
        if len(polls) == 1:
            return {"ok": False, "reason": "too many requests: at most 100 per client"}
        return {"ok": True, "goal": goal}
    d = late_daemon(replies={"goto": {"ok": True, "goal_id": 7, "duration_s": 0.1}, "goal": poll})
    with Client(d.endpoint, arm_id=config.arm_id, timeout_s=2.0, client_id="me", raise_refused=False) as client:
        done = client.goto([0.1, 0.2, 0.3, 0.4], wait=True, timeout_s=30)
    assert done["state"] == "reached" and len(polls) >= 2
    assert all(p.get("client") == "me" for p in polls)        # its own rate bucket at the daemon


def test_sessions_use_no_shared_memory(config):
    """A reply over zenoh's 3 kB shm threshold (a status with a goal's report) must not need a POSIX shm pool."""
    import json

    from beltarmd.io.zenoh_interface import session_config
    conf = session_config(config.zenoh, listen=["tcp/127.0.0.1:7999"])
    assert json.loads(conf.get_json("transport/shared_memory/enabled")) is False

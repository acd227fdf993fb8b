"""The command-line tools behave like Unix tools and the configuration they print loads back (issue 16):
--print-config round-trips, another arm's URDF needs no tool frame without a payload (--tool-frame names
one), a closed pipe ends quietly, a URDF given as --config gets a hint, zenoh errors are one line."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest
import yaml

from conftest import REPO

from beltarmd.description.config import load_config
from beltarmd.errors import ConfigError
from beltarmd.io.zenoh_interface import zenoh_error_text
from beltarmd.model.arm import load_arm

VENV_BIN = __import__("pathlib").Path(sys.executable).parent


def run(*args, **kwargs):
    return subprocess.run(list(args), capture_output=True, text=True, cwd=REPO, timeout=120, **kwargs)


@pytest.mark.parametrize("name", ["beltarm.yaml", "beltarm-vcan.yaml", "beltarm-socketcan.yaml"])
def test_print_config_loads_back_as_the_same_description(name, tmp_path):
    out = run(str(VENV_BIN / "beltarmd"), "check", "--config", str(REPO / "config" / name), "--print-config")
    assert out.returncode == 0, out.stderr
    printed = tmp_path / "effective.yaml"
    printed.write_text(out.stdout)
    assert "null" not in out.stdout                       # absent values left out, not written as null
    original, again = load_config(REPO / "config" / name), load_config(printed)
    from beltarmd.daemon.check import effective_config_yaml
    assert effective_config_yaml(again) == effective_config_yaml(original) == out.stdout   # a fixed point
    assert again.description_hash == original.description_hash


def _urdf_without_tool(tmp_path):
    text = (REPO / "config" / "beltarm.urdf").read_text()
    text = text.replace('<link name="tool"/>', "").replace('<child link="tool"/>', '<child link="tcp"/>')
    text = text.replace("</robot>", '  <link name="tcp"/>\n</robot>')
    path = tmp_path / "other.urdf"
    path.write_text(text)
    return path


def test_another_urdf_without_the_tool_frame(tmp_path):
    urdf = _urdf_without_tool(tmp_path)
    arm = load_arm(urdf=urdf, payload_kg=0.0)             # no payload: no tool frame needed
    assert arm.tool_frame is None
    with pytest.raises(ConfigError, match="--tool-frame NAME"):
        load_arm(urdf=urdf)                               # the config's 1 kg payload needs one
    named = load_arm(urdf=urdf, tool_frame="tcp")
    assert named.tool_frame == "tcp" and named.payload_kg == 1.0
    # the payload sits at the named frame: the same inertia as our own URDF's tool frame
    ours = load_arm()
    assert abs(named.model.inertias[4].mass - ours.model.inertias[4].mass) < 1e-12
    with pytest.raises(ConfigError, match="'nope' is not a link"):
        load_arm(urdf=urdf, payload_kg=0.0, tool_frame="nope")


def test_cli_commands_take_another_urdf_and_tool_frame(tmp_path):
    urdf = _urdf_without_tool(tmp_path)
    modes = run(sys.executable, "-m", "beltarmd.cli.beltarm", "vibration-modes", "--samples", "50", "--urdf", str(urdf),
                "--payload", "0", "--json")
    assert modes.returncode == 0, modes.stderr
    named = run(sys.executable, "-m", "beltarmd.cli.beltarm", "vibration-modes", "--samples", "50", "--urdf", str(urdf),
                "--tool-frame", "tcp", "--json")
    assert named.returncode == 0, named.stderr
    assert json.loads(named.stdout)["min_hz"][0] < json.loads(modes.stdout)["min_hz"][0]   # 1 kg payload
    refused = run(sys.executable, "-m", "beltarmd.cli.beltarm", "vibration-modes", "--urdf", str(urdf))
    assert refused.returncode == 2 and "--tool-frame" in refused.stderr and "Traceback" not in refused.stderr
    fmu = run(sys.executable, "-m", "beltarmd.cli.beltarm", "fmu", "build", "--urdf", str(urdf), "--payload", "0",
              "--output", str(tmp_path / "other.fmu"))
    assert fmu.returncode == 0, fmu.stderr


def test_a_closed_pipe_ends_quietly():
    for command in ([sys.executable, "-m", "beltarmd.cli.beltarm", "transmission"],
                    [str(VENV_BIN / "beltarmd"), "check", "--print-config"]):
        proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=REPO)
        proc.stdout.close()                               # as `| head` does once it has its lines
        err = proc.stderr.read().decode()
        code = proc.wait(timeout=120)
        assert "Traceback" not in err and "BrokenPipe" not in err, err
        assert code in (0, 141), (command, code, err)


def test_a_urdf_as_config_gets_a_hint():
    out = run(str(VENV_BIN / "beltarmd"), "check", "--config", str(REPO / "config" / "beltarm.urdf"))
    assert out.returncode == 2
    assert "URDF" in out.stderr and "robot.urdf" in out.stderr and "--urdf" in out.stderr


def test_zenoh_errors_lose_their_rust_source_paths():
    raw = ("Can not create a new TCP listener bound to tcp/127.0.0.1:7447: [127.0.0.1:7447: Address already in "
           "use (os error 98) at /root/.cargo/git/checkouts/zenoh-9c599d5ef3e0480e/cc83980/io/zenoh-link-commons/"
           "src/tcp.rs:61.] at /root/.cargo/git/checkouts/zenoh/io/zenoh-links/zenoh-link-tcp/src/unicast.rs:338.")
    text = zenoh_error_text(raw)
    assert ".rs" not in text and "/root" not in text
    assert text.endswith("tcp/127.0.0.1:7447: address already in use")


def test_daemon_on_a_taken_port_says_so_in_one_line():
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        out = run(str(VENV_BIN / "beltarmd"), "--listen", f"tcp/127.0.0.1:{port}", "--no-realtime")
    assert out.returncode == 2
    lines = [line for line in out.stderr.splitlines() if "error" in line]
    assert len(lines) == 1 and "address already in use" in lines[0] and ".rs" not in lines[0], out.stderr


def test_cosim_exit_status_says_whether_the_run_did_what_was_asked():
    from beltarmd.cli.cmd_cosim import completed
    done = {"faults": [], "goal_state": "done"}
    assert completed(done, None)
    assert not completed({"faults": [], "goal_state": "aborted"}, None)          # e.g. path tolerance
    assert not completed({"faults": ["fault: motor m3: no reply"], "goal_state": "done"}, None)
    assert not completed({"faults": [], "goal_state": "tracking"}, None)         # never finished
    assert completed({"faults": [], "goal_state": "tracking"}, 0.3)              # --seconds 0.3: as asked

"""Attacks by another user of the same machine, or by whoever writes a configuration: the emulated CAN
wires' runtime directory pre-created by someone else, configurations that extend a secret file, alias
bombs, oversized files, and recording / trajectory directories that are the system's or writable by all.
Each one must be refused, and no refusal may print a foreign file's content."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from beltarmd.daemon.check import check_config
from beltarmd.description.config import MAX_CONFIG_BYTES, load_config
from beltarmd.errors import ConfigError
from beltarmd.io import runtime
from beltarmd.sim.host import Wire
from beltarmd.io.can.unixcan import ENV_DIR, runtime_dir

DEFAULT = Path(__file__).resolve().parents[1] / "config" / "beltarm.yaml"
BELTARMD = Path(sys.executable).parent / "beltarmd"
NOBODY = 65534


@pytest.fixture
def fallback(tmp_path, monkeypatch):
    """runtime_dir() with neither BELTARM_CAN_DIR nor XDG_RUNTIME_DIR: /tmp/beltarm-can-<uid>, here under tmp_path."""
    monkeypatch.delenv(ENV_DIR, raising=False)
    monkeypatch.delenv("XDG_RUNTIME_DIR", raising=False)
    shared = tmp_path / "tmp"
    shared.mkdir(mode=0o1777)
    os.chmod(shared, 0o1777)
    monkeypatch.setattr(runtime.tempfile, "gettempdir", lambda: str(shared))
    return shared / f"beltarm-can-{os.getuid()}"


def test_the_fallback_runtime_dir_is_created_private(fallback):
    assert runtime_dir() == str(fallback)
    assert (fallback.stat().st_mode & 0o777) == 0o700 and fallback.stat().st_uid == os.geteuid()
    assert runtime_dir() == str(fallback)            # one's own, again: accepted


def test_a_runtime_dir_precreated_mode_0777_is_refused(fallback):
    fallback.mkdir()
    os.chmod(fallback, 0o777)
    with pytest.raises(PermissionError, match="0777"):
        runtime_dir()
    with pytest.raises(PermissionError):
        Wire("can0", 1_000_000)                     # no wire joins it


@pytest.mark.skipif(os.geteuid() != 0, reason="handing a directory to another user needs root")
def test_a_runtime_dir_owned_by_another_user_is_refused(fallback):
    fallback.mkdir(mode=0o700)
    os.chown(fallback, NOBODY, NOBODY)
    try:
        with pytest.raises(PermissionError, match=f"uid {NOBODY}"):
            runtime_dir()
    finally:                                # pytest's clean-up cannot remove another user's directory
        os.chown(fallback, os.geteuid(), os.getegid())


def test_a_runtime_dir_that_is_a_symlink_is_refused(fallback, tmp_path):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir(mode=0o700)
    fallback.symlink_to(elsewhere)
    with pytest.raises(PermissionError, match="not a directory"):
        runtime_dir()


def test_an_explicit_runtime_dir_open_to_others_is_refused(tmp_path, monkeypatch):
    d = tmp_path / "can"
    d.mkdir()
    os.chmod(d, 0o750)
    monkeypatch.setenv(ENV_DIR, str(d))
    with pytest.raises(PermissionError, match="0750"):
        runtime_dir()


# ------------------------------------------------------------------ configurations
SECRET = "root:$6$s3cr3tHash:19000:0:99999:7:::"


def _config(tmp_path, text: str) -> Path:
    path = tmp_path / "beltarm.yaml"
    path.write_text(text)
    return path


def _check(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(BELTARMD), "check", "--config", str(path)], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("secret", [SECRET + "\ndaemon:*:19000::::::\n", "password: hunter2-secret\n",
                                    "- " + SECRET + "\n", "\x00\xff" + SECRET, SECRET + "\n  bad: [\n"])
def test_extends_a_secret_file_prints_none_of_it(tmp_path, secret):
    victim = tmp_path / "shadow"
    victim.write_bytes(secret.encode("latin-1"))
    with pytest.raises(ConfigError) as exc:
        load_config(_config(tmp_path, f"extends: {victim}\n"))
    for piece in ("s3cr3t", "hunter2", "19000", "daemon"):
        assert piece not in str(exc.value), exc.value


def test_a_typo_in_a_section_name_is_still_named(tmp_path):
    with pytest.raises(ConfigError, match="saftey"):
        load_config(_config(tmp_path, f"extends: {DEFAULT}\nsaftey: {{}}\n"))


def test_a_yaml_alias_bomb_is_refused(tmp_path):
    levels = ['a0: &a0 ["x", "x", "x", "x", "x", "x", "x", "x", "x", "x"]']
    levels += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 10)}]" for i in range(1, 9)]
    path = _config(tmp_path, f"extends: {DEFAULT}\nsim:\n  " + "\n  ".join(levels) + "\n")
    out = _check(path)
    assert out.returncode == 2 and "aliases are expanded" in out.stderr, out.stderr


def test_an_oversized_or_endless_config_is_refused(tmp_path):
    big = _config(tmp_path, f"extends: {DEFAULT}\n" + "#" * (MAX_CONFIG_BYTES + 10) + "\n")
    with pytest.raises(ConfigError, match="larger than"):
        load_config(big)
    with pytest.raises(ConfigError, match="larger than"):
        load_config("/dev/zero")


def test_check_refuses_system_or_open_recording_and_trajectory_dirs(tmp_path):
    open_dir = tmp_path / "shared"
    open_dir.mkdir()
    os.chmod(open_dir, 0o777)
    path = _config(tmp_path, f"extends: {DEFAULT}\ncontrol:\n  recording_dir: /\n  trajectory_dir: /etc\n"
                             f"  extra_trajectory_dirs: [\"/\", \"/root\", {str(open_dir)!r}]\n")
    report = check_config(load_config(path))
    assert not report["ok"]
    text = "\n".join(report["errors"])
    for what in ("control.recording_dir: / is a system", "control.trajectory_dir: /etc is a system",
                 "extra_trajectory_dirs[0]: / is a system", "extra_trajectory_dirs[1]: /root is a system",
                 "extra_trajectory_dirs[2]", "writable by others"):
        assert what in text, text
    own = tmp_path / "own"
    own.mkdir(mode=0o755)
    os.chmod(own, 0o755)
    fine = _config(tmp_path, f"extends: {DEFAULT}\ncontrol:\n  recording_dir: {own}\n  trajectory_dir: {own}\n")
    assert check_config(load_config(fine))["ok"]

"""Who can reach the arm by default: the embedded default listens on ``local``, a Unix socket in a directory
of the daemon's user's own (0700): only that user's processes reach it; a listener beyond loopback without
access control is refused (daemon and `beltarmd check`) unless security.allow_open."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

from beltarmd.daemon.check import check_config
from beltarmd.description.config import load_config
from beltarmd.errors import ConfigError
from beltarmd.io.zenoh_interface import LOCAL_DIR_ENV, resolve_endpoints
from beltarmd.io.zenoh_security import daemon_session_extra

DEFAULT = Path(__file__).resolve().parents[1] / "config" / "beltarm.yaml"
NOBODY = 65534
SYSTEM_PYTHON = "/usr/bin/python3"     # one that another user may run (the venv's may sit under /root)


def _config(tmp_path, extra: str = ""):
    path = tmp_path / "beltarm.yaml"
    path.write_text(f"extends: {DEFAULT}\n{extra}")
    return load_config(path)


def test_the_default_listens_on_a_socket_of_this_users_own():
    config = load_config(DEFAULT)
    assert config.zenoh.listen == ("local",) and not config.security.allow_open
    assert daemon_session_extra(config, config.zenoh.listen, []) == {}


@pytest.fixture
def local_dir(tmp_path, monkeypatch):
    d = tmp_path / "run" / "beltarm"
    monkeypatch.setenv(LOCAL_DIR_ENV, str(d))
    return d


def test_local_is_a_unix_socket_in_a_private_directory(local_dir):
    assert resolve_endpoints(["local", "tcp/127.0.0.1:7447"], listening=True) == [
        f"unixsock-stream/{local_dir}/zenoh.sock", "tcp/127.0.0.1:7447"]
    assert (local_dir.stat().st_mode & 0o777) == 0o700 and local_dir.stat().st_uid == os.geteuid()


def test_a_client_does_not_create_the_directory_and_says_so(local_dir):
    with pytest.raises(ConfigError, match="does not exist"):
        resolve_endpoints(["local"], listening=False)
    assert not local_dir.exists()


@pytest.mark.parametrize("mode", [0o755, 0o777, 0o770])
def test_a_local_directory_others_can_enter_is_refused(local_dir, mode):
    local_dir.mkdir(parents=True)
    os.chmod(local_dir, mode)
    for listening in (True, False):
        with pytest.raises(ConfigError, match=f"{mode:04o}"):
            resolve_endpoints(["local"], listening=listening)


@pytest.mark.skipif(os.geteuid() != 0 or not os.path.exists(SYSTEM_PYTHON), reason="acting as another user needs root")
def test_another_user_cannot_reach_the_default_daemon(local_dir):
    """As the attack: another uid (nobody) connects to the default listener's socket directly (no client of
    ours, no check of its own): the kernel refuses, the directory is this user's, 0700. And a directory
    nobody pre-created for us is refused before the daemon would listen in it."""
    from beltarmd.io.zenoh_interface import open_session, session_config
    config = load_config(DEFAULT)
    session = open_session(session_config(config.zenoh), "test")
    try:
        path = str(local_dir / "zenoh.sock")
        probe = ("import socket, sys\ns = socket.socket(socket.AF_UNIX)\ntry:\n    s.connect(sys.argv[1])\n"
                 "    print('connected')\nexcept OSError as e:\n    print(type(e).__name__)\n")
        out = subprocess.run([SYSTEM_PYTHON, "-c", probe, path], user=NOBODY, group=NOBODY, text=True,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, timeout=60).stdout
        assert out.strip() == "PermissionError", out
        mine = subprocess.run([sys.executable, "-c", probe, path], text=True, stdout=subprocess.PIPE, timeout=60)
        assert mine.stdout.strip() == "connected"      # this user's processes do reach it
    finally:
        session.close()


@pytest.mark.skipif(os.geteuid() != 0, reason="handing a directory to another user needs root")
def test_a_local_directory_precreated_by_another_user_is_refused(local_dir):
    local_dir.mkdir(parents=True, mode=0o700)
    os.chown(local_dir, NOBODY, NOBODY)
    try:
        with pytest.raises(ConfigError, match=f"uid {NOBODY}"):
            resolve_endpoints(["local"], listening=True)
    finally:                                # pytest's clean-up cannot remove another user's directory
        os.chown(local_dir, os.geteuid(), os.getegid())


@pytest.mark.parametrize("endpoint", ["tcp/0.0.0.0:7447", "tcp/[::]:7447", "tcp/10.0.0.5:7447"])
def test_an_open_listener_without_access_control_is_refused(tmp_path, endpoint):
    config = _config(tmp_path, f"zenoh:\n  listen: [{endpoint!r}]\n")
    with pytest.raises(ConfigError, match="allow_open"):
        daemon_session_extra(config, [endpoint], [])
    report = check_config(config)
    assert not report["ok"] and any("beyond loopback" in e for e in report["errors"])


def test_allow_open_lets_it_listen_with_a_warning(tmp_path, caplog):
    config = _config(tmp_path, "zenoh:\n  listen: ['tcp/0.0.0.0:7447']\nsecurity:\n  allow_open: true\n")
    assert daemon_session_extra(config, ["tcp/0.0.0.0:7447"], []) == {}
    assert "anyone who reaches it" in caplog.text
    report = check_config(config)
    assert report["ok"] and any("beyond loopback" in w for w in report["warnings"])


@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tcp/localhost:7447",
                                      "unixsock-stream//run/beltarmd/zenoh.sock"])
def test_local_listeners_need_nothing(tmp_path, endpoint):
    config = _config(tmp_path)
    assert daemon_session_extra(config, [endpoint], []) == {}

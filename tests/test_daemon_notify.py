"""sd_notify by hand: datagrams on a socket of the test's own."""
import os
import socket

from beltarmd.daemon.notify import Notifier


def _socket(tmp_path, abstract=False):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    if abstract:
        name = f"beltarmd-test-{os.getpid()}"
        s.bind("\0" + name)
        path = "@" + name
    else:
        path = str(tmp_path / "notify.sock")
        s.bind(path)
    s.settimeout(1.0)
    return s, path


def test_ready_watchdog_stopping(tmp_path):
    sock, path = _socket(tmp_path)
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000"})
    assert n.enabled and n.watchdog_interval_s == 0.2
    assert n.ready("up")
    msg = sock.recv(4096).decode()
    assert msg.startswith("READY=1\n") and f"MAINPID={os.getpid()}" in msg and "STATUS=up" in msg
    assert n.watchdog()
    assert sock.recv(4096) == b"WATCHDOG=1"
    assert n.stopping()
    assert sock.recv(4096) == b"STOPPING=1"
    n.close()


def test_abstract_namespace(tmp_path):
    sock, path = _socket(tmp_path, abstract=True)
    n = Notifier({"NOTIFY_SOCKET": path})
    assert n.watchdog_interval_s == 0.0          # no WATCHDOG_USEC: no keep-alives asked for
    assert n.status("x")
    assert sock.recv(4096) == b"STATUS=x"


def test_without_socket_nothing_happens():
    n = Notifier({})
    assert not n.enabled and not n.ready() and not n.watchdog()


def test_watchdog_for_another_pid_is_ignored(tmp_path):
    sock, path = _socket(tmp_path)
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "100000", "WATCHDOG_PID": "1"})
    assert n.watchdog_interval_s == 0.0


def test_missing_socket_does_not_raise(tmp_path):
    n = Notifier({"NOTIFY_SOCKET": str(tmp_path / "gone.sock")})
    assert n.ready() is False

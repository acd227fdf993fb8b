"""Who can reach the arm by default: the embedded default listens on loopback only; a listener beyond
loopback without access control is refused (daemon and `beltarmd check`) unless security.allow_open."""
from pathlib import Path

import pytest

from beltarmd.daemon.check import check_config
from beltarmd.description.config import load_config
from beltarmd.errors import ConfigError
from beltarmd.io.zenoh_security import daemon_session_extra

DEFAULT = Path(__file__).resolve().parents[1] / "config" / "beltarm.yaml"


def _config(tmp_path, extra: str = ""):
    path = tmp_path / "beltarm.yaml"
    path.write_text(f"extends: {DEFAULT}\n{extra}")
    return load_config(path)


def test_the_default_listens_on_loopback_only():
    config = load_config(DEFAULT)
    assert config["zenoh"]["listen"] == ["tcp/127.0.0.1:7447"] and not config["security"]["allow_open"]
    assert daemon_session_extra(config, config["zenoh"]["listen"], []) == {}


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

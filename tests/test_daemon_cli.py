"""The `beltarmd` entry point: `check` dispatch and user errors without traceback (no daemon started)."""
import json

from beltarmd.cli.beltarmctl import main as beltarmctl
from beltarmd.daemon.main import main as beltarmd


def test_check_is_dispatched(capsys):
    assert beltarmd(["check", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["ok"] is True


def test_bad_config_is_a_clear_error(tmp_path, capsys):
    assert beltarmd(["--config", str(tmp_path / "missing.yaml")]) == 2
    err = capsys.readouterr().err
    assert "cannot read the arm description" in err and "Traceback" not in err


def test_beltarmctl_without_daemon_says_so(capsys):
    assert beltarmctl(["--connect", "tcp/127.0.0.1:9", "status"]) == 2
    err = capsys.readouterr().err
    assert "cannot reach a beltarmd at tcp/127.0.0.1:9" in err and "Traceback" not in err

"""Paths a remote request names, confined (issue 17): ``record`` writes only new files, by bare name, in
``control.recording_dir``; ``run`` loads only library names or files inside the trajectory directories.
Each test is an attack that must be refused, with nothing written or revealed outside."""
import os

import pytest

from beltarmd.daemon.recorder import Recorder, open_recording
from beltarmd.description.config import load_config
from beltarmd.errors import BeltarmError


@pytest.fixture
def recording_dir(tmp_path):
    d = tmp_path / "recordings"
    d.mkdir()
    return d


@pytest.fixture
def config(config, recording_dir):
    return load_config(config.path, overrides={"control": {"recording_dir": str(recording_dir)}})


@pytest.mark.parametrize("name", ["../escape.mcap", "sub/run.mcap", "/etc/beltarm.mcap", "..", ".", ".hidden.mcap",
                                  "..\\\\x.mcap", "run.mcap/../../escape.mcap", "nul\\0.mcap", ".mcap"])
def test_record_path_traversal_is_refused(config, recording_dir, tmp_path, name):
    before = sorted(p.name for p in tmp_path.rglob("*"))
    reply = Recorder(config).command({"action": "start", "path": name})
    assert reply["ok"] is False and "record" in reply["reason"], reply
    assert sorted(p.name for p in tmp_path.rglob("*")) == before          # nothing created anywhere
    assert not os.path.exists("/etc/beltarm.mcap")


def test_record_never_follows_a_symlink_nor_overwrites(config, recording_dir, tmp_path):
    victim = tmp_path / "victim.conf"                  # a non-.mcap file outside, reached through a .mcap link
    victim.write_text("precious")
    (recording_dir / "link.mcap").symlink_to(victim)
    (recording_dir / "dangling.mcap").symlink_to(tmp_path / "created-through-link")
    (recording_dir / "old.mcap").write_bytes(b"an earlier run")
    rec = Recorder(config)
    for name in ("link.mcap", "dangling.mcap", "old.mcap"):
        reply = rec.command({"action": "start", "path": name})
        assert reply["ok"] is False and "exists" in reply["reason"], reply
    assert victim.read_text() == "precious" and not (tmp_path / "created-through-link").exists()
    assert (recording_dir / "old.mcap").read_bytes() == b"an earlier run"
    assert rec.command({"action": "start", "path": "new.mcap"})["recording"] is True      # a new name is fine
    rec.close()
    assert (recording_dir / "new.mcap").stat().st_size > 0


def test_record_directory_is_not_created(config, tmp_path, monkeypatch):
    config = load_config(config.path, overrides={"control": {"recording_dir": str(tmp_path / "missing" / "dir")}})
    reply = Recorder(config).command({"action": "start", "path": "run.mcap"})
    assert reply["ok"] is False and "not created" in reply["reason"]
    assert not (tmp_path / "missing").exists()
    with pytest.raises(BeltarmError, match="recordings end in .mcap"):
        open_recording(tmp_path, "run.txt")


def test_run_paths_confined_to_the_trajectory_directories(config, tmp_path):
    from beltarmd.errors import TrajectoryFileError
    from beltarmd.planning.library import TrajectoryLibrary
    lib, extra, outside = (tmp_path / n for n in ("library", "extra", "outside"))
    for d in (lib, extra, outside):
        d.mkdir()
        (d / "t.npz").write_bytes(b"junk")              # readable only where allowed: "not a readable .npz"
    (lib / "escape.npz").symlink_to(outside / "t.npz")
    library = TrajectoryLibrary(lib, config, extra_dirs=[extra])
    for allowed in ("t", lib / "t.npz", "t.npz", extra / "t.npz"):
        with pytest.raises(TrajectoryFileError, match="not a readable .npz"):
            library.load(allowed)
    refusals = {}
    for probe in (outside / "t.npz", "../outside/t.npz", lib / "escape.npz", "/etc/passwd", "/nonexistent/x.npz",
                  extra / ".." / "outside" / "t.npz", "escape", "/"):
        with pytest.raises(TrajectoryFileError, match="not looked up") as err:
            library.load(probe)
        refusals[str(probe)] = str(err.value).split(": ", 1)[1]     # after the name asked for
    assert len(set(refusals.values())) == 1                # the same answer whether the file exists or not
    for probe in ("t\x00", "a\x00/../t.npz", lib / "t\x00.npz"):   # the fuzz campaign's traceback: a clear refusal
        with pytest.raises(TrajectoryFileError, match="NUL byte; not looked up"):
            library.load(probe)

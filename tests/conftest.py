"""Shared test fixtures: the default arm description and helpers to write broken variants of it."""
from __future__ import annotations

from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = REPO / "config" / "beltarm.yaml"


@pytest.fixture(scope="session")
def config():
    from beltarmd.description.config import load_config
    return load_config(DEFAULT_CONFIG)


@pytest.fixture(scope="session")
def arm(config):
    from beltarmd.model.arm import load_arm
    return load_arm(config)


@pytest.fixture
def write_config(tmp_path):
    """write_config(edit) -> path of a copy of the default config after edit(data) (data is the YAML dict);
    the URDF is copied beside it, so relative paths keep working."""
    def _write(edit=None, urdf_text=None, raw_text=None):
        urdf = tmp_path / "beltarm.urdf"
        urdf.write_text(urdf_text if urdf_text is not None else (REPO / "config" / "beltarm.urdf").read_text())
        path = tmp_path / "beltarm.yaml"
        if raw_text is not None:
            path.write_text(raw_text)
            return path
        data = yaml.safe_load(DEFAULT_CONFIG.read_text())
        data["control"]["trajectory_dir"] = str(REPO / "config" / "trajectories")
        if edit:
            edit(data)
        path.write_text(yaml.safe_dump(data, sort_keys=False))
        return path
    return _write

"""The command-line contract of `beltarm transmission` and `beltarm vibration-modes`."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from conftest import REPO


def beltarm(*args):
    proc = subprocess.run([sys.executable, "-m", "beltarmd.cli.beltarm", *args], capture_output=True, text=True,
                          cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def test_transmission_json():
    out = json.loads(beltarm("transmission", "--json"))
    assert set(out) == {"S", "S_T", "S_from_graph", "g", "K_mu", "K_theta", "condition_number"}
    np.testing.assert_allclose(out["S"], np.array(out["S_T"]).T)
    np.testing.assert_allclose(out["S"], out["S_from_graph"], atol=1e-12)
    assert len(out["g"]) == 6 and len(out["K_mu"]) == 4
    assert np.array(out["K_theta"]).shape == (4, 4)


def test_transmission_table():
    text = beltarm("transmission")
    assert "structure matrix" in text and "K_theta" in text


def test_modes_json_and_plot(tmp_path):
    png = tmp_path / "modes.png"
    out = json.loads(beltarm("vibration-modes", "--samples", "300", "--seed", "1", "--plot", str(png), "--json"))
    assert out["samples"] == 300 and len(out["min_hz"]) == 4 and len(out["max_hz"]) == 4
    assert all(lo <= hi for lo, hi in zip(out["min_hz"], out["max_hz"]))
    assert out["min_hz"] == sorted(out["min_hz"])
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"


def test_modes_without_payload_are_higher():
    heavy = json.loads(beltarm("vibration-modes", "--samples", "200", "--json"))
    light = json.loads(beltarm("vibration-modes", "--samples", "200", "--payload", "0", "--json"))
    assert light["min_hz"][0] > heavy["min_hz"][0]


def test_modes_with_replacement_urdf(tmp_path):
    text = (REPO / "config" / "beltarm.urdf").read_text().replace('<mass value="0.78"/>', '<mass value="1.56"/>')
    urdf = tmp_path / "heavy.urdf"
    urdf.write_text(text)
    heavy = json.loads(beltarm("vibration-modes", "--samples", "200", "--urdf", str(urdf), "--json"))
    base = json.loads(beltarm("vibration-modes", "--samples", "200", "--json"))
    assert heavy["min_hz"][0] < base["min_hz"][0]

"""config/beltarm-vcan.yaml is the arm's configuration with only its buses (and the rate) changed."""
import sys
from pathlib import Path

import pytest

from beltarmd.description.config import load_config

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools" / "hil"))

import vcan_config  # noqa: E402


def test_vcan_config_is_up_to_date_with_beltarm_yaml():
    assert not vcan_config.is_stale(), \
        "config/beltarm-vcan.yaml is stale: run  .venv/bin/python tools/hil/vcan_config.py"


def test_vcan_config_differs_only_in_buses_and_rate():
    base = load_config(vcan_config.BASE)
    vcan = load_config(vcan_config.TARGET)
    assert vcan.description_hash == base.description_hash  # same arm: the trajectory library applies
    assert vcan["buses"] == {name: {**bus, "interface": "socketcan", "channel": "v" + bus["channel"]}
                             for name, bus in base["buses"].items()}
    assert [b["channel"] for b in vcan["buses"].values()] == ["vcan0", "vcan1"]
    assert vcan["control"]["rate_hz"] == vcan_config.RATE_HZ < base["control"]["rate_hz"]
    overridden = {name: value for name, (value, _) in vcan_config.CONTROL_OVERRIDES.items()}
    assert vcan["control"] == {**base["control"], **overridden}
    for section in set(base.data) - {"buses", "control"}:
        assert vcan[section] == base[section], section


def test_generator_refuses_a_base_without_the_expected_lines():
    with pytest.raises(ValueError, match="bus line"):
        vcan_config.vcan_config_text("control:\n  rate_hz: 1000\n  reply_timeout_s: 5.0e-4\n")
    with pytest.raises(ValueError, match="rate_hz"):  # the first override
        vcan_config.vcan_config_text("buses:\n  can0: {interface: virtual, channel: can0, bitrate: 1000000}\n")

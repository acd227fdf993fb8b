"""The typed config: every schema key in config/beltarm.yaml, frozen sections, values as the YAML has them."""
from __future__ import annotations

import dataclasses

import pytest
import yaml

from beltarmd.description import sections as sec
from beltarmd.description.config import DEFAULT_CONFIG, SCHEMA, _OrNull, load_config
from beltarmd.description.schema import Checked, List, Map, Struct


def _struct(spec):
    while isinstance(spec, (Checked, _OrNull)):
        spec = spec.inner
    return spec


def _missing(spec, value, path):
    """Schema keys absent from ``value`` (a YAML mapping), as dotted paths; list items need each key in one."""
    spec = _struct(spec)
    if isinstance(spec, Struct) and isinstance(value, dict):
        out = []
        for key, entry in spec.fields.items():
            inner = entry[0] if isinstance(entry, tuple) else entry
            if key not in value:
                out.append(f"{path}{key}")
            else:
                out += _missing(inner, value[key], f"{path}{key}.")
        return out
    if isinstance(spec, List) and isinstance(value, list) and isinstance(_struct(spec.item), Struct) and value:
        keys = set().union(*(v.keys() for v in value if isinstance(v, dict)))
        out = [f"{path}[].{k}" for k in _struct(spec.item).fields if k not in keys]
        return out + [m for v in value for m in _missing(spec.item, v, f"{path}[].") if not m.endswith(
            tuple(f".{k}" for k in _struct(spec.item).fields))]
    if isinstance(spec, Map) and isinstance(value, dict):
        return [m for v in value.values() for m in _missing(spec.value, v, f"{path}*.")]
    return []


def test_every_schema_key_is_in_the_default_config():
    data = yaml.safe_load(DEFAULT_CONFIG.read_text())
    assert _missing(SCHEMA, data, "") == []


def test_sections_are_frozen_and_tuples():
    config = load_config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.control.rate_hz = 10.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.motors[0].name = "x"
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.control = config.control
    with pytest.raises(TypeError):
        config.buses["can0"] = config.buses["can1"]
    assert isinstance(config.motors, tuple) and isinstance(config.control.joint_lower_rad, tuple)


def test_loaded_values_equal_the_yamls():
    config = load_config()
    data = yaml.safe_load(DEFAULT_CONFIG.read_text())
    assert config.control.rate_hz == data["control"]["rate_hz"]
    assert config.safety.missing_reply_ticks == data["safety"]["missing_reply_ticks"]
    assert config.planning.time_budget_s == data["planning"]["time_budget_s"]
    assert [m.name for m in config.motors] == [m["name"] for m in data["motors"]]
    full = config.to_dict()
    for section in ("control", "safety", "planning", "zenoh", "can", "sim", "security", "calibration"):
        for key, value in data[section].items():
            if key.endswith("_dir") or key == "file" and value is not None:
                continue   # resolved against the config's directory
            assert full[section][key] == value, f"{section}.{key}"
            assert sec.plain(getattr(getattr(config, section), key)) == value, f"{section}.{key}"


def test_build_refuses_keys_other_than_the_fields():
    with pytest.raises(TypeError, match="expected the keys"):
        sec.build(sec.CanConfig, {"reply_can_id": 0})


def test_derived_values():
    config = load_config()
    assert config.control.period_s == pytest.approx(1.0 / config.control.rate_hz)
    assert config.planning.reply_timeout_s < sec.GATEWAY_REPLY_TIMEOUT_S
    assert config.safety.enable_reply_timeout_s < sec.GATEWAY_REPLY_TIMEOUT_S
    assert config.control.read_wait_s <= 0.9 * config.control.period_s

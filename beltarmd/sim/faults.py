"""Fault injection of the simulated motors: a plain object whose fields may be set at run time.

The simulator reads the fields on every frame, so ``arm.faults.silent_motors = {2}`` takes effect at
the next reply. Fractions are probabilities per reply, drawn from a generator seeded by ``seed`` (a run
with the same commands and faults is repeatable).

* ``drop_fraction``: replies dropped at random.
* ``delay_s``: every reply is sent this much later (s).
* ``silent_motors``: motor indices (0-based, config order) that stop answering (they still obey commands).
* ``corrupt_fraction``: replies corrupted, alternately truncated (3 bytes) and with the position's top bit
  flipped (a jump of half the position range, which no motor can make in a tick).
* ``out_of_range_fraction``: replies with the position at the rim of its range (saturated: unknown).
* ``unknown_id_fraction``: replies carrying an id that no motor on that bus has.
* ``bus_off``: bus names that are off: nothing passes either way; entering and leaving bus-off sends an
  error frame (socketcan classes CAN_ERR_BUSOFF / CAN_ERR_RESTARTED) to the other nodes.
* ``blocked_joint``: a joint index the plant holds fixed (FMU parameter ``joint_blocked_i``), or None.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

from ..errors import ConfigError

N_MOTORS = 4


@dataclass
class Faults:
    drop_fraction: float = 0.0
    delay_s: float = 0.0
    silent_motors: set = field(default_factory=set)
    corrupt_fraction: float = 0.0
    out_of_range_fraction: float = 0.0
    unknown_id_fraction: float = 0.0
    bus_off: set = field(default_factory=set)
    blocked_joint: int | None = None
    seed: int = 0

    @classmethod
    def from_config(cls, config) -> "Faults":
        """The ``sim.faults`` section; bus names are checked against ``buses``."""
        f = config.sim.faults
        unknown = sorted(set(f.bus_off) - set(config.buses))
        if unknown:
            raise ConfigError(f"{config.path}: sim.faults.bus_off: unknown bus(es) {unknown}; "
                              f"buses are {sorted(config.buses)}")
        return cls(drop_fraction=f.drop_fraction, delay_s=f.delay_s, silent_motors=set(f.silent_motors),
                   corrupt_fraction=f.corrupt_fraction, out_of_range_fraction=f.out_of_range_fraction,
                   unknown_id_fraction=f.unknown_id_fraction, bus_off=set(f.bus_off),
                   blocked_joint=f.blocked_joint, seed=f.seed)

    def update(self, **values) -> None:
        """Set several fields at once (names as above); unknown names or bad values raise ValueError."""
        for name, value in values.items():
            if name not in self.__dataclass_fields__:
                raise ValueError(f"unknown fault {name!r}; faults are {sorted(self.__dataclass_fields__)}")
            if name.endswith("_fraction") and not (isinstance(value, (int, float)) and 0.0 <= value <= 1.0):
                raise ValueError(f"{name}: expected a fraction in [0, 1], got {value!r}")
            if name == "delay_s" and not (isinstance(value, (int, float)) and 0.0 <= value <= 1.0):
                raise ValueError(f"delay_s: expected seconds in [0, 1], got {value!r}")
            if name == "silent_motors":
                value = set(value)
                if not value <= set(range(N_MOTORS)):
                    raise ValueError(f"silent_motors: expected motor indices 0..{N_MOTORS - 1}, got {sorted(value)}")
            if name == "bus_off":
                value = {value} if isinstance(value, str) else set(value)
            if name == "seed" and not (isinstance(value, int) and not isinstance(value, bool) and value >= 0):
                raise ValueError(f"seed: expected an integer >= 0, got {value!r}")
            if name == "blocked_joint" and value is not None and value not in range(N_MOTORS):
                raise ValueError(f"blocked_joint: expected a joint index 0..{N_MOTORS - 1} or None, got {value!r}")
            setattr(self, name, value)

    def clear(self) -> None:
        """Every fault off (the seed stays)."""
        self.update(drop_fraction=0.0, delay_s=0.0, silent_motors=set(), corrupt_fraction=0.0,
                    out_of_range_fraction=0.0, unknown_id_fraction=0.0, bus_off=set(), blocked_joint=None)

    def as_dict(self) -> dict:
        d = asdict(self)
        d["silent_motors"] = sorted(self.silent_motors)
        d["bus_off"] = sorted(self.bus_off)
        return d


def serve_faults(session, key: str, set_faults):
    """A zenoh queryable on ``key``: a query's JSON object payload sets faults (``set_faults(dict) -> dict``);
    every reply is the faults now as JSON (with ``counters``: what was injected so far), or an error.
    Returns (queryable, key)."""
    import json

    import zenoh

    def on_query(query):
        try:
            text = query.payload.to_string() if query.payload is not None else ""
            reply = set_faults(json.loads(text) if text.strip() else {})
            query.reply(query.key_expr, json.dumps(reply), encoding=zenoh.Encoding.APPLICATION_JSON)
        except (ValueError, TypeError) as exc:
            query.reply_err(json.dumps({"error": str(exc)}))
    return session.declare_queryable(key, on_query), key

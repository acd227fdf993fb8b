"""Simulated motors on CAN with the plant FMU as their physics (``beltarm sim``; the daemon's embedded
default). :class:`beltarmd.sim.host.SimHost` is the entry point (compiled: ``simhost.c``); ``Faults`` its
run-time fault injection; ``decode_truth`` reads the ground truth it publishes on ``beltarm/<arm_id>/sim/truth``."""
from .faults import Faults
from .truth import decode_truth, truth_key

__all__ = ["Faults", "decode_truth", "truth_key"]

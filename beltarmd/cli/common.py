"""What every command-line tool shares: model options, JSON output, and user errors without traceback."""
from __future__ import annotations

import json
import sys
from functools import wraps

import numpy as np

from ..errors import BeltarmError


def add_model_options(parser) -> None:
    """--config/--urdf/--payload: the arm description and its overrides."""
    parser.add_argument("--config", help="arm description YAML (default: config/beltarm.yaml)")
    parser.add_argument("--urdf", help="replace the config's URDF (four revolute joints in chain order)")
    parser.add_argument("--payload", type=float, metavar="KG",
                        help="point mass at the tool frame (default: the config's; 0 adds none)")


def to_jsonable(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, dict):
        return {k: to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    return value


def print_json(obj) -> None:
    print(json.dumps(to_jsonable(obj)), flush=True)


def user_errors(main):
    """Wrap a CLI entry point: BeltarmError -> 'error: ...' on stderr and exit code 2."""
    @wraps(main)
    def wrapper(*args, **kwargs):
        try:
            return main(*args, **kwargs)
        except BeltarmError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            return 130
    return wrapper

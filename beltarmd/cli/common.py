"""What every command-line tool shares: model options, JSON output, and user errors without traceback."""
from __future__ import annotations

import json
import os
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
    parser.add_argument("--tool-frame", metavar="NAME",
                        help="the URDF link the payload sits at (default: the config's robot.tool_frame; "
                             "a URDF without it needs none with --payload 0)")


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


EXIT_BROKEN_PIPE = 128 + 13        # as a shell reports a process ended by SIGPIPE


def quiet_broken_pipe() -> int:
    """The reader of stdout went away (``... | head``): end quietly, as Unix tools do. Python would
    otherwise print a traceback, and another one when it flushes stdout at exit."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass
    return EXIT_BROKEN_PIPE


def closed_pipe_quiet(main):
    """Wrap a CLI entry point: a closed stdout (``| head``) ends it quietly (exit 141, as for SIGPIPE)."""
    @wraps(main)
    def wrapper(*args, **kwargs):
        try:
            return main(*args, **kwargs)
        except BrokenPipeError:
            return quiet_broken_pipe()
    return wrapper


def user_errors(main):
    """Wrap a CLI entry point: BeltarmError -> 'error: ...' on stderr and exit code 2; a closed stdout
    (``| head``) ends quietly; Ctrl-C exits 130."""
    @closed_pipe_quiet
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

"""A small declarative validator for the YAML arm description.

Each spec checks one value and returns it normalised (floats as float, defaults filled in). Errors
name the key path (``motors[2].can_id``), the YAML line, what was expected and what was found.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import yaml

from ..errors import ConfigError

Path = tuple  # of str | int


def format_path(path: Path) -> str:
    out = ""
    for part in path:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "<top level>"


class Context:
    """Where we are: the file, and the YAML line of every key path (from ``yaml.compose``)."""

    def __init__(self, filename: str, lines: dict[Path, int | tuple[str, int]]):
        self.filename = filename
        self.lines = lines  # path -> line, or (file, line) for keys that came from another file

    def error(self, path: Path, message: str) -> ConfigError:
        probe = tuple(path)
        while probe and probe not in self.lines:
            probe = probe[:-1]
        filename, line = self.filename, self.lines.get(probe)
        if isinstance(line, tuple):
            filename, line = line
        where = f"{filename}:{line}" if line else filename
        return ConfigError(f"{where}: {format_path(path)}: {message}")


def _describe(value: Any) -> str:
    text = repr(value)
    return f"{type(value).__name__} {text[:60]}"


class Spec:
    description = "a value"

    def check(self, value: Any, path: Path, ctx: Context) -> Any:  # pragma: no cover - interface
        raise NotImplementedError


@dataclass
class Num(Spec):
    min: float | None = None
    max: float | None = None
    exclusive_min: bool = False

    @property
    def description(self) -> str:
        lo = "" if self.min is None else (f" > {self.min}" if self.exclusive_min else f" >= {self.min}")
        hi = "" if self.max is None else f" <= {self.max}"
        return f"a number{lo}{hi}"

    def check(self, value, path, ctx):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ctx.error(path, f"expected {self.description}, got {_describe(value)}")
        value = float(value)
        if not math.isfinite(value):
            raise ctx.error(path, f"expected a finite number, got {value}")
        if self.min is not None and (value <= self.min if self.exclusive_min else value < self.min):
            raise ctx.error(path, f"expected {self.description}, got {value}")
        if self.max is not None and value > self.max:
            raise ctx.error(path, f"expected {self.description}, got {value}")
        return value


@dataclass
class Int(Spec):
    min: int | None = None
    max: int | None = None

    @property
    def description(self) -> str:
        return f"an integer in [{self.min}, {self.max}]" if self.min is not None else "an integer"

    def check(self, value, path, ctx):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ctx.error(path, f"expected {self.description}, got {_describe(value)}")
        if (self.min is not None and value < self.min) or (self.max is not None and value > self.max):
            raise ctx.error(path, f"expected {self.description}, got {value}")
        return value


@dataclass
class Str(Spec):
    choices: tuple | None = None

    @property
    def description(self) -> str:
        return f"one of {list(self.choices)}" if self.choices else "a string"

    def check(self, value, path, ctx):
        if not isinstance(value, str) or not value:
            raise ctx.error(path, f"expected {self.description}, got {_describe(value)}")
        if self.choices and value not in self.choices:
            raise ctx.error(path, f"expected {self.description}, got {value!r}")
        return value


class Bool(Spec):
    description = "true or false"

    def check(self, value, path, ctx):
        if not isinstance(value, bool):
            raise ctx.error(path, f"expected {self.description}, got {_describe(value)}")
        return value


@dataclass
class List(Spec):
    item: Spec
    length: int | None = None
    min_length: int = 0

    @property
    def description(self) -> str:
        n = f"{self.length} " if self.length is not None else ""
        return f"a list of {n}items, each {self.item.description}"

    def check(self, value, path, ctx):
        if not isinstance(value, list):
            raise ctx.error(path, f"expected {self.description}, got {_describe(value)}")
        if self.length is not None and len(value) != self.length:
            raise ctx.error(path, f"expected a list of exactly {self.length} items, got {len(value)}")
        if len(value) < self.min_length:
            raise ctx.error(path, f"expected at least {self.min_length} items, got {len(value)}")
        return [self.item.check(v, path + (i,), ctx) for i, v in enumerate(value)]


@dataclass
class Map(Spec):
    """A mapping with free keys (names, body numbers) and one spec for all values."""

    key: Spec
    value: Spec
    min_length: int = 0

    @property
    def description(self) -> str:
        return f"a mapping of {self.key.description} to {self.value.description}"

    def check(self, value, path, ctx):
        if not isinstance(value, dict):
            raise ctx.error(path, f"expected {self.description}, got {_describe(value)}")
        if len(value) < self.min_length:
            raise ctx.error(path, f"expected at least {self.min_length} entries, got {len(value)}")
        return {self.key.check(k, path + (str(k),), ctx): self.value.check(v, path + (str(k),), ctx)
                for k, v in value.items()}


REQUIRED = object()


@dataclass
class Struct(Spec):
    """A mapping with fixed keys: ``{key: spec}`` or ``{key: (spec, default)}``; unknown keys are errors."""

    fields: dict
    description: str = "a mapping"

    def check(self, value, path, ctx):
        if not isinstance(value, dict):
            raise ctx.error(path, f"expected a mapping with keys {sorted(self.fields)}, got {_describe(value)}")
        unknown = [k for k in value if k not in self.fields]
        if unknown:
            raise ctx.error(path + (str(unknown[0]),),
                            f"unknown key {unknown[0]!r}; expected one of {sorted(self.fields)}")
        out = {}
        for key, entry in self.fields.items():
            spec, default = entry if isinstance(entry, tuple) else (entry, REQUIRED)
            if key in value:
                out[key] = spec.check(value[key], path + (key,), ctx)
            elif default is REQUIRED:
                raise ctx.error(path + (key,), f"missing key {key!r} ({spec.description})")
            else:
                out[key] = default() if callable(default) else default
        return out


@dataclass
class Checked(Spec):
    """A spec followed by a check of its own: ``test(value)`` returns an error text or None."""

    inner: Spec
    test: Callable[[Any], str | None] = field(default=lambda v: None)

    @property
    def description(self) -> str:
        return self.inner.description

    def check(self, value, path, ctx):
        value = self.inner.check(value, path, ctx)
        problem = self.test(value)
        if problem:
            raise ctx.error(path, problem)
        return value


MAX_YAML_NODES = 100_000     # values in a description once its aliases are expanded (the default has ~1000)


def _check_expansion(node, filename: str) -> None:
    """ConfigError when ``node``, its aliases expanded, has more than MAX_YAML_NODES values (an alias bomb):
    counted with each node's expanded size computed once."""
    sizes: dict[int, int] = {}
    stack = [(node, False)] if node is not None else []
    while stack:
        n, done = stack.pop()
        if id(n) in sizes:
            continue
        children = ([c for kv in n.value for c in kv] if isinstance(n, yaml.MappingNode) else
                    list(n.value) if isinstance(n, yaml.SequenceNode) else [])
        if not done:
            stack.append((n, True))
            stack.extend((c, False) for c in children if id(c) not in sizes)
            continue
        sizes[id(n)] = total = 1 + sum(sizes.get(id(c), 1) for c in children)
        if total > MAX_YAML_NODES:
            raise ConfigError(f"{filename}: more than {MAX_YAML_NODES} values once its aliases are expanded "
                              f"(an alias bomb?): not an arm description")


def load_yaml_with_lines(text: str, filename: str) -> tuple[Any, Context]:
    """Parse YAML; return the data and a Context that knows the line of every key path."""
    if text.lstrip().startswith("<"):
        raise ConfigError(f"{filename}: this is XML (a URDF?), not a YAML arm description; the description "
                          f"(like config/beltarm.yaml) names its URDF under robot.urdf, and the beltarm "
                          f"commands take --urdf FILE to replace it")
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
        _check_expansion(node, filename)
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"{filename}:{mark.line + 1}" if mark else filename
        raise ConfigError(f"{where}: not valid YAML: {getattr(exc, 'problem', exc)}") from None
    except RecursionError:
        raise ConfigError(f"{filename}: nested too deeply: not an arm description") from None
    lines: dict[Path, int] = {}

    def walk(n, path):
        if isinstance(n, yaml.MappingNode):
            for k, v in n.value:
                key = path + (str(k.value),)
                lines[key] = k.start_mark.line + 1
                walk(v, key)
        elif isinstance(n, yaml.SequenceNode):
            for i, v in enumerate(n.value):
                lines[path + (i,)] = v.start_mark.line + 1
                walk(v, path + (i,))

    if node is not None:
        walk(node, ())
    return data, Context(filename, lines)

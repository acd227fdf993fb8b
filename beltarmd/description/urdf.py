"""The arm's URDF: validation and the Pinocchio model built from it.

``check_urdf`` validates the file (XML, four revolute joints in a chain, the tool frame) with messages
that name the file and line; ``build_model`` returns a ``pin.Model`` with the payload as a point mass at
the tool frame and, for planning, the end-effector rotational inertia scaled (paper §VI-B).
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pinocchio as pin

from ..errors import ConfigError
from ..joints import N_JOINTS


def _line_of(text: str, needle: str) -> int | None:
    for number, line in enumerate(text.splitlines(), start=1):
        if needle in line:
            return number
    return None


TOOL_FRAME_HINT = "name another link with --tool-frame NAME (robot.tool_frame); with no payload none is needed"


def _checked(path: Path, tool_frame: str | None) -> tuple[str, pin.Model]:
    """All checks of the URDF (the tool frame's only when one is named); its text and Pinocchio's model."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the URDF: {exc.strerror}") from None
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise ConfigError(f"{path}:{exc.position[0]}: not valid XML: {exc}") from None
    if root.tag != "robot":
        raise ConfigError(f"{path}:1: expected a <robot> root element, got <{root.tag}>")
    joints = root.findall("joint")
    moving = [j for j in joints if j.get("type") != "fixed"]
    for j in moving:
        if j.get("type") not in ("revolute", "continuous"):
            line = _line_of(text, f'name="{j.get("name")}"')
            raise ConfigError(f"{path}:{line}: joint {j.get('name')!r} is {j.get('type')!r}; "
                              f"the arm has {N_JOINTS} revolute joints and no others")
    if len(moving) != N_JOINTS:
        raise ConfigError(f"{path}: expected {N_JOINTS} revolute joints in a chain, found {len(moving)} "
                          f"({[j.get('name') for j in moving]})")
    parents = [j.find("parent").get("link") for j in moving if j.find("parent") is not None]
    children = [j.find("child").get("link") for j in moving if j.find("child") is not None]
    for a, b in zip(children, parents[1:]):
        # the next revolute joint may hang off a fixed chain of the previous child; accept direct only
        if a != b:
            line = _line_of(text, f'<parent link="{b}"')
            raise ConfigError(f"{path}:{line}: revolute joints must form one serial chain in file order: "
                              f"expected parent {a!r}, got {b!r}")
    for link in root.findall("link"):
        if link.find("inertial") is None:
            continue
        mass = link.find("inertial/mass")
        try:
            m = float(mass.get("value")) if mass is not None else float("nan")
        except (TypeError, ValueError):
            m = float("nan")
        if not np.isfinite(m) or m < 0:
            line = _line_of(text, f'<link name="{link.get("name")}"')
            raise ConfigError(f"{path}:{line}: link {link.get('name')!r}: expected a mass >= 0 kg")
    if tool_frame is not None and tool_frame not in {link.get("name") for link in root.findall("link")}:
        raise ConfigError(f"{path}: the tool frame {tool_frame!r} is not a link of the URDF: {TOOL_FRAME_HINT}")
    try:
        model = pin.buildModelFromXML(text)
    except Exception as exc:  # Pinocchio's own parser has the last word
        raise ConfigError(f"{path}: Pinocchio cannot build a model from this URDF: {exc}") from None
    return text, model


def urdf_has_link(path: Path, name: str) -> bool:
    """Whether the URDF at ``path`` has a link ``name`` (False when it cannot be read: checked later)."""
    try:
        return any(link.get("name") == name for link in ET.parse(path).getroot().findall("link"))
    except (OSError, ET.ParseError):
        return False


def check_urdf(path: Path, tool_frame: str | None = "tool") -> str:
    """Validate the URDF; return its text. Raises ConfigError naming file, line and problem."""
    return _checked(path, tool_frame)[0]


def build_model(urdf_path: Path, payload_kg: float = 0.0, tool_frame: str | None = "tool",
                ee_inertia_scale: float = 1.0) -> pin.Model:
    """The 4-DOF Pinocchio model: payload at the tool frame, last body's rotational inertia scaled.
    ``tool_frame`` None: the URDF need not have one (then no payload can be placed)."""
    if payload_kg > 0.0 and tool_frame is None:
        raise ConfigError(f"{urdf_path}: a payload of {payload_kg:g} kg needs a tool frame: {TOOL_FRAME_HINT}")
    _, model = _checked(urdf_path, tool_frame)
    if model.nq != N_JOINTS or model.nv != N_JOINTS:
        raise ConfigError(f"{urdf_path}: expected nq = nv = {N_JOINTS}, got nq = {model.nq}, nv = {model.nv} "
                          "(continuous joints have nq = 2: use revolute)")
    last = model.njoints - 1
    if ee_inertia_scale != 1.0:
        inertia = model.inertias[last]
        model.inertias[last] = pin.Inertia(inertia.mass, inertia.lever, inertia.inertia * ee_inertia_scale)
    if payload_kg > 0.0:
        frame = model.frames[model.getFrameId(tool_frame)]
        placement = frame.placement  # relative to its parent joint
        point = pin.Inertia(payload_kg, placement.translation, np.zeros((3, 3)))
        model.inertias[frame.parentJoint] = model.inertias[frame.parentJoint] + point
    return model

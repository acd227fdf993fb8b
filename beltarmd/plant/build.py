"""Build the plant FMU: the arm's numbers (config + URDF through Pinocchio's parsed model) go into a
generated header, the variable list into ``variables.h`` and ``modelDescription.xml``; gcc compiles
fmu/*.c with warnings as errors and the result is zipped as an FMI 2.0 Co-Simulation FMU.

The built FMU never imports Python: everything it needs is in the headers written here.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import uuid
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np

from ..description.config import ArmConfig, load_config
from ..description.urdf import TOOL_FRAME_HINT
from ..errors import BeltarmError
from ..model.arm import load_arm
from .variables import KINDS, N_JOINTS, Variable, by_type, plant_variables

REPO_ROOT = Path(__file__).resolve().parents[2]
FMU_SOURCES = REPO_ROOT / "fmu"
C_SOURCES = ("model.c", "fmi2.c")
C_HEADERS = ("model.h", "include/fmi2Functions.h", "include/fmi2FunctionTypes.h", "include/fmi2TypesPlatform.h")
MODEL_IDENTIFIER = "beltarm"
CFLAGS = ["-Wall", "-Wextra", "-Werror", "-O2", "-shared", "-fPIC"]

# Plant defaults the config does not hold (CHOSEN: belts of toothed rubber damp a few percent).
BELT_DAMPING_RATIO = 0.02
COULOMB_VELOCITY_RAD_S = 0.05
INTERNAL_STEP_S = 5.0e-4  # 2 RK4 sub-steps per 1 ms: modes within 0.01 %, see tools/bench_fmu.py
GRAVITY_M_S2 = 9.81

UNITS = {  # FMI unit name -> SI base-unit exponents
    "rad": {"rad": 1}, "rad/s": {"rad": 1, "s": -1}, "N.m": {"kg": 1, "m": 2, "s": -2},
    "N.m/rad": {"kg": 1, "m": 2, "s": -2, "rad": -1}, "N.m.s/rad": {"kg": 1, "m": 2, "s": -1, "rad": -1},
    "J": {"kg": 1, "m": 2, "s": -2}, "kg": {"kg": 1}, "kg.m2": {"kg": 1, "m": 2}, "m/s2": {"m": 1, "s": -2},
    "s": {"s": 1}, "1": {},
}


def plant_defaults(config: ArmConfig, payload_kg: float | None = None) -> dict:
    """Start values of the FMU's parameters from the config (see variables.plant_variables)."""
    from ..model.stiffness import actuation_stiffness

    from ..description.firmware import joint_stops_rad

    motors = config.motors
    stops = joint_stops_rad(config)
    return {
        "payload_mass": float(config.robot.payload_kg if payload_kg is None else payload_kg),
        "belt_stiffness": [float(k) for k in actuation_stiffness(config.belt_chains)],
        "belt_damping_ratio": BELT_DAMPING_RATIO,
        "rotor_inertia": [float(m.rotor_inertia_kgm2) for m in motors],
        "motor_viscous_friction": [float(m.viscous_friction_Nms) for m in motors],
        "motor_torque_limit": [float(m.torque_limit_Nm) for m in motors],
        "gravity": GRAVITY_M_S2,
        "coulomb_velocity": COULOMB_VELOCITY_RAD_S,
        "internal_step": INTERNAL_STEP_S,
        "joint_stop_lower": [float(x) for x in stops[0]],
        "joint_stop_upper": [float(x) for x in stops[1]],
    }


# ---------------------------------------------------------------------------------------- generated C

def _c_array(values) -> str:
    arr = np.asarray(values, dtype=float)
    if arr.ndim == 1:
        return "{" + ", ".join(repr(float(x)) for x in arr) + "}"
    return "{" + ", ".join(_c_array(row) for row in arr) + "}"


def description_header(config: ArmConfig, urdf: str | Path | None, tool_frame: str | None = None,
                       payload_kg: float | None = None) -> str:
    """description.h: S, the joint placements and axes, the body inertias (no payload) and the
    payload point, all from Pinocchio's model of the URDF. Another URDF without a tool frame (none named,
    no payload): the payload point is the last joint's origin."""
    import pinocchio as pin

    arm = load_arm(config, urdf=urdf, payload_kg=0.0, tool_frame=tool_frame)
    payload = config.robot.payload_kg if payload_kg is None else payload_kg
    if payload > 0.0 and arm.tool_frame is None:
        raise BeltarmError(f"{urdf}: a payload of {payload:g} kg needs a tool frame: {TOOL_FRAME_HINT}")
    model = arm.model
    parents, rotations, translations, axes = [], [], [], []
    masses, coms, inertias = [], [], []
    for j in range(1, model.njoints):
        joint = model.joints[j]
        jdata = joint.createData()
        joint.calc(jdata, pin.neutral(model)[joint.idx_q:joint.idx_q + joint.nq])
        S = np.asarray(jdata.S).ravel()  # Pinocchio's motion subspace, (linear; angular)
        if joint.nq != 1 or joint.nv != 1 or np.linalg.norm(S[:3]) > 1e-12 or abs(np.linalg.norm(S[3:]) - 1) > 1e-9:
            raise BeltarmError(f"joint {model.names[j]!r}: the plant supports revolute joints only "
                               f"({joint.shortname()})")
        placement = model.jointPlacements[j]
        parents.append(model.parents[j] - 1)
        rotations.append(placement.rotation)
        translations.append(placement.translation)
        axes.append(S[3:])
        inertia = model.inertias[j]
        masses.append(inertia.mass)
        coms.append(inertia.lever)
        inertias.append(inertia.inertia)
    if arm.tool_frame is not None:
        frame = model.frames[model.getFrameId(arm.tool_frame)]
        payload_body, payload_position = frame.parentJoint - 1, frame.placement.translation
    else:
        payload_body, payload_position = N_JOINTS - 1, np.zeros(3)
    S = arm.transmission.S
    return "\n".join([
        "/* Generated by beltarmd.plant.build from the arm description; do not edit. */",
        "#ifndef BELTARM_DESCRIPTION_H",
        "#define BELTARM_DESCRIPTION_H",
        "",
        f'#define MODEL_GUID "{{GUID}}"',
        f"/* description_hash {config.description_hash} */",
        "",
        "/* mu = S theta */",
        f"static const double STRUCTURE_MATRIX[{N_JOINTS}][{N_JOINTS}] = {_c_array(S)};",
        "/* joint i: parent body index (-1: base), placement x_parent = R x_joint + p, unit axis in the joint frame */",
        f"static const int JOINT_PARENT[{N_JOINTS}] = {{{', '.join(str(p) for p in parents)}}};",
        f"static const double JOINT_ROTATION[{N_JOINTS}][3][3] = {_c_array(rotations)};",
        f"static const double JOINT_TRANSLATION[{N_JOINTS}][3] = {_c_array(translations)};",
        f"static const double JOINT_AXIS[{N_JOINTS}][3] = {_c_array(axes)};",
        f"static const int JOINT_ROTATION_IS_IDENTITY[{N_JOINTS}] = "
        f"{{{', '.join(str(int(np.array_equal(r, np.eye(3)))) for r in rotations)}}};",
        "/* body i (moved by joint i), in its joint frame: mass (kg), centre of mass (m), inertia about it (kg m^2) */",
        f"static const double BODY_MASS[{N_JOINTS}] = {_c_array(masses)};",
        f"static const double BODY_COM[{N_JOINTS}][3] = {_c_array(coms)};",
        f"static const double BODY_INERTIA[{N_JOINTS}][3][3] = {_c_array(inertias)};",
        "/* the payload point mass: body and position of the tool frame in that body's joint frame (m) */",
        f"static const int PAYLOAD_BODY = {payload_body};",
        f"static const double PAYLOAD_POSITION[3] = {_c_array(payload_position)};",
        "",
        "#endif",
        "",
    ])


def variables_header(variables: list[Variable]) -> str:
    """variables.h: value reference -> (name, offset in Model, kind, start) per type."""
    lines = ["/* Generated by beltarmd.plant.build from beltarmd/plant/variables.py; do not edit. */",
             "#ifndef BELTARM_VARIABLES_H", "#define BELTARM_VARIABLES_H", "", "#include <stddef.h>", "",
             '#include "model.h"', "",
             "enum { KIND_INPUT, KIND_OUTPUT, KIND_FIXED, KIND_TUNABLE, KIND_CALCULATED };",
             "typedef struct { const char *name; size_t offset; int kind; double start; } RealVariable;",
             "typedef struct { const char *name; size_t offset; int kind; int start; } BooleanVariable;", ""]
    kind_c = {"input": "KIND_INPUT", "output": "KIND_OUTPUT", "fixed": "KIND_FIXED", "tunable": "KIND_TUNABLE",
              "calculated": "KIND_CALCULATED"}
    for type_, c_type in (("Real", "RealVariable"), ("Boolean", "BooleanVariable")):
        rows = by_type(variables, type_)
        lines.append(f"#define N_{type_.upper()}_VARIABLES {len(rows)}")
        lines.append(f"static const {c_type} {type_.upper()}_VARIABLES[] = {{")
        for vr, v in enumerate(rows):
            start = v.start if v.start is not None else 0
            start_c = str(int(bool(start))) if type_ == "Boolean" else repr(float(start))
            lines.append(f'    {{"{v.name}", offsetof(Model, {v.field}), {kind_c[v.kind]}, {start_c}}},  /* {vr} */')
        lines.append("};")
        lines.append("")
    lines += ["#endif", ""]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------- modelDescription.xml

def model_description(variables: list[Variable], guid: str, description_hash: str) -> str:
    root = ET.Element("fmiModelDescription", {
        "fmiVersion": "2.0", "modelName": "beltarm", "guid": guid,
        "description": f"belt-driven 4-DOF arm with compliant belts (description_hash {description_hash})",
        "generationTool": "beltarmd.plant", "variableNamingConvention": "flat",
        "numberOfEventIndicators": "0",
    })
    cosimulation = ET.SubElement(root, "CoSimulation", {
        "modelIdentifier": MODEL_IDENTIFIER, "canHandleVariableCommunicationStepSize": "true",
        "canGetAndSetFMUstate": "true", "canSerializeFMUstate": "false",
        "providesDirectionalDerivative": "false", "canInterpolateInputs": "false",
        "maxOutputDerivativeOrder": "0", "canBeInstantiatedOnlyOncePerProcess": "false",
        "canNotUseMemoryManagementFunctions": "true",
    })
    files = ET.SubElement(cosimulation, "SourceFiles")  # what an importer compiles from sources/
    for name in C_SOURCES:
        ET.SubElement(files, "File", {"name": name})
    units = ET.SubElement(root, "UnitDefinitions")
    for name, exponents in UNITS.items():
        unit = ET.SubElement(units, "Unit", {"name": name})
        ET.SubElement(unit, "BaseUnit", {k: str(e) for k, e in exponents.items()})
    categories = ET.SubElement(root, "LogCategories")
    ET.SubElement(categories, "Category", {"name": "logStatusError", "description": "errors: bad parameters or inputs"})
    ET.SubElement(root, "DefaultExperiment", {"startTime": "0.0", "stopTime": "1.0", "stepSize": "0.001"})
    scalars = ET.SubElement(root, "ModelVariables")
    refs: dict[str, int] = {}
    outputs: list[int] = []
    calculated: list[int] = []
    for index, v in enumerate(variables, start=1):
        causality, variability, initial = KINDS[v.kind]
        refs[v.type] = refs.get(v.type, -1) + 1
        attributes = {"name": v.name, "valueReference": str(refs[v.type]), "description": v.description,
                      "causality": causality, "variability": variability}
        if initial:
            attributes["initial"] = initial
        element = ET.SubElement(scalars, "ScalarVariable", attributes)
        typed = {}
        if v.unit:
            typed["unit"] = v.unit
        if v.start is not None:
            typed["start"] = ("true" if v.start else "false") if v.type == "Boolean" else repr(float(v.start))
        ET.SubElement(element, v.type, typed)
        if v.kind == "output":
            outputs.append(index)
        if v.kind == "calculated":
            calculated.append(index)
    structure = ET.SubElement(root, "ModelStructure")
    for tag, indices in (("Outputs", outputs), ("InitialUnknowns", sorted(outputs + calculated))):
        section = ET.SubElement(structure, tag)
        for index in indices:
            ET.SubElement(section, "Unknown", {"index": str(index)})
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


# ---------------------------------------------------------------------------------------- build

def _generate(config: ArmConfig, urdf, payload_kg, tool_frame=None) -> tuple[str, dict[str, str]]:
    """(guid, {path in the FMU: text}) for everything but the binary. The GUID hashes all of it."""
    variables = plant_variables(plant_defaults(config, payload_kg))
    # flat in sources/ (the FMI headers too), as importers that compile the sources expect
    texts = {f"sources/{Path(name).name}": (FMU_SOURCES / name).read_text() for name in C_SOURCES + C_HEADERS}
    texts["sources/variables.h"] = variables_header(variables)
    description = description_header(config, urdf, tool_frame, payload_kg)
    digest = hashlib.sha256("\0".join(f"{k}\0{t}" for k, t in sorted(texts.items())).encode()
                            + description.encode()).hexdigest()
    guid = "{" + str(uuid.uuid5(uuid.NAMESPACE_URL, f"beltarm-fmu:{digest}")) + "}"
    texts["sources/description.h"] = description.replace("{GUID}", guid)
    texts["modelDescription.xml"] = model_description(variables, guid, config.description_hash)
    return guid, texts


def _compile(sources_dir: Path, output: Path) -> None:
    if shutil.which("gcc") is None:
        raise BeltarmError("gcc is needed to build the plant FMU but is not on PATH")
    command = ["gcc", *CFLAGS, f"-I{sources_dir}",
               *[str(sources_dir / name) for name in C_SOURCES], "-o", str(output), "-lm"]
    result = subprocess.run(command, capture_output=True, text=True)
    if result.returncode != 0:
        raise BeltarmError(f"gcc failed building the plant FMU:\n{result.stderr.strip()}")


def build_fmu(config: str | Path | ArmConfig | None = None, urdf: str | Path | None = None,
              payload_kg: float | None = None, output: str | Path | None = None,
              tool_frame: str | None = None) -> Path:
    """Build the FMU for this arm description and return its path.

    ``urdf`` replaces the config's URDF, ``payload_kg`` the start value of ``payload_mass``,
    ``tool_frame`` the config's ``robot.tool_frame`` (where the payload sits). The default
    ``output`` is build/fmu/beltarm-<description hash>.fmu under the repository root.
    """
    cfg = config if isinstance(config, ArmConfig) else load_config(config)
    output = Path(output) if output else default_fmu_path(cfg)
    if output.suffix != ".fmu":
        raise BeltarmError(f"--output {output}: expected a file name ending in .fmu")
    if payload_kg is not None and not (np.isfinite(payload_kg) and payload_kg >= 0):
        raise BeltarmError(f"payload {payload_kg} kg: expected a finite mass >= 0 kg")
    _, texts = _generate(cfg, urdf, payload_kg, tool_frame)
    output.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="beltarm-fmu-") as tmp:
        tmp = Path(tmp)
        for name, text in texts.items():
            (tmp / name).parent.mkdir(parents=True, exist_ok=True)
            (tmp / name).write_text(text)
        binary = tmp / "binaries" / "linux64" / f"{MODEL_IDENTIFIER}.so"
        binary.parent.mkdir(parents=True)
        _compile(tmp / "sources", binary)
        partial = output.with_name(f".{output.name}.{os.getpid()}.part")
        with zipfile.ZipFile(partial, "w", zipfile.ZIP_DEFLATED) as fmu:
            for name in sorted(texts):
                fmu.write(tmp / name, name)
            fmu.write(binary, f"binaries/linux64/{MODEL_IDENTIFIER}.so")
        os.replace(partial, output)  # atomic: a concurrent reader sees the old or the new FMU
    return output


def default_fmu_path(config: ArmConfig, cache_dir: str | Path | None = None) -> Path:
    """build/fmu/beltarm-<first 12 hex digits of the description hash>.fmu (or in ``cache_dir``)."""
    directory = Path(cache_dir) if cache_dir is not None else REPO_ROOT / "build" / "fmu"
    return directory / f"beltarm-{config.description_hash[:12]}.fmu"


def _fmu_guid(path: Path) -> str | None:
    try:
        with zipfile.ZipFile(path) as fmu:
            return ET.fromstring(fmu.read("modelDescription.xml")).get("guid")
    except (OSError, KeyError, zipfile.BadZipFile, ET.ParseError):
        return None


def ensure_fmu(config: str | Path | ArmConfig | None = None, cache_dir: str | Path | None = None) -> Path:
    """The FMU for this config, built on first use and rebuilt when the config, URDF, motor data or
    C sources change (the GUID hashes all of them, so a stale build is detected by its GUID)."""
    cfg = config if isinstance(config, ArmConfig) else load_config(config)
    path = default_fmu_path(cfg, cache_dir)
    guid, _ = _generate(cfg, None, None)
    if path.exists() and _fmu_guid(path) == guid:
        return path
    return build_fmu(cfg, output=path)

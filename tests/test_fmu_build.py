"""The plant FMU as a file: a valid FMI 2.0 CS FMU with the issue's interface, numbers from the config,
sources that build elsewhere, warnings as errors, and the cache of ensure_fmu."""
from __future__ import annotations

import shutil
import subprocess
import zipfile

import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.validation import validate_fmu

from beltarmd.errors import BeltarmError
from beltarmd.plant import build, build_fmu, ensure_fmu

N = range(1, 5)
INPUTS = [f"{g}_{i}" for g in ("motor_torque", "motor_position_setpoint", "motor_velocity_setpoint",
                                "motor_stiffness", "motor_damping") for i in N]
OUTPUTS = ([f"{g}_{i}" for g in ("motor_angle", "motor_velocity", "joint_angle", "joint_velocity", "belt_torque",
                                 "motor_torque_applied") for i in N] + ["total_energy", "substeps"])
PARAMETERS = (["payload_mass", "belt_damping_ratio", "gravity", "motors_locked"]
              + [f"{g}_{i}" for g in ("belt_stiffness", "rotor_inertia", "motor_viscous_friction",
                                      "motor_torque_limit", "joint_viscous_friction", "joint_coulomb_friction",
                                      "initial_joint_angle", "initial_joint_velocity", "joint_blocked")
                 for i in N])


@pytest.fixture(scope="module")
def fmu(config):
    return ensure_fmu(config)


def test_fmu_validates_and_has_the_interface(fmu):
    assert validate_fmu(str(fmu)) == []
    md = read_model_description(str(fmu))
    assert md.fmiVersion == "2.0" and md.coSimulation is not None
    variables = {v.name: v for v in md.modelVariables}
    assert {v.name for v in md.modelVariables if v.causality == "input"} == set(INPUTS)
    assert {unknown.variable.name for unknown in md.outputs} == set(OUTPUTS)  # ModelStructure/Outputs
    for name in PARAMETERS:
        assert variables[name].causality == "parameter" and variables[name].start is not None, name
    for name in INPUTS:
        assert variables[name].start is not None
    units = {"motor_angle_1": "rad", "motor_velocity_2": "rad/s", "belt_torque_3": "N.m", "total_energy": "J",
             "belt_stiffness_4": "N.m/rad", "rotor_inertia_1": "kg.m2", "payload_mass": "kg", "gravity": "m/s2"}
    for name, unit in units.items():
        assert variables[name].unit == unit, name
    with zipfile.ZipFile(fmu) as z:
        names = set(z.namelist())
    ident = md.coSimulation.modelIdentifier
    assert f"binaries/linux64/{ident}.so" in names
    assert {"sources/model.c", "sources/model.h", "sources/fmi2.c", "sources/description.h",
            "sources/variables.h"} <= names


def test_start_values_come_from_the_config(fmu, arm, config, tmp_path):
    variables = {v.name: v for v in read_model_description(str(fmu)).modelVariables}
    for i in N:
        assert float(variables[f"belt_stiffness_{i}"].start) == pytest.approx(arm.K_mu[i - 1], rel=1e-12)
        motor = config.motors[i - 1]
        assert float(variables[f"rotor_inertia_{i}"].start) == motor.rotor_inertia_kgm2
        assert float(variables[f"motor_viscous_friction_{i}"].start) == motor.viscous_friction_Nms
        assert float(variables[f"motor_torque_limit_{i}"].start) == 6.0
    assert float(variables["payload_mass"].start) == config.robot.payload_kg
    light = build_fmu(config, payload_kg=0.25, output=tmp_path / "light.fmu")
    light_vars = {v.name: v for v in read_model_description(str(light)).modelVariables}
    assert float(light_vars["payload_mass"].start) == 0.25
    assert read_model_description(str(light)).guid != read_model_description(str(fmu)).guid


def test_sources_in_the_fmu_build_elsewhere(fmu, tmp_path):
    with zipfile.ZipFile(fmu) as z:
        z.extractall(tmp_path)
    src = tmp_path / "sources"
    out = tmp_path / "again.so"
    subprocess.run(["gcc", *build.CFLAGS, f"-I{src}", str(src / "model.c"),
                    str(src / "fmi2.c"), "-o", str(out), "-lm"], check=True, capture_output=True)
    nm = subprocess.run(["nm", "-D", "--defined-only", str(out)], capture_output=True, text=True).stdout
    for symbol in ("fmi2Instantiate", "fmi2DoStep", "fmi2GetReal", "fmi2SetReal", "fmi2FreeInstance"):
        assert symbol in nm


def test_fmpy_compiles_the_sources_into_a_working_fmu(fmu, tmp_path):
    """An importer's own build (fmpy: CMake from <SourceFiles>) gives a binary that behaves the same."""
    from fmpy.build import build_platform_binary

    from beltarmd.plant.runner import PlantFMU

    unzipped = tmp_path / "unzipped"
    with zipfile.ZipFile(fmu) as z:
        z.extractall(unzipped)
    binary = unzipped / "binaries" / "linux64" / "beltarm.so"
    binary.unlink()
    (tmp_path / "cmake").mkdir()
    build_platform_binary(unzipped, build_dir=tmp_path / "cmake")
    assert binary.exists()
    rebuilt = tmp_path / "rebuilt.fmu"
    shutil.make_archive(str(rebuilt.with_suffix("")), "zip", unzipped)
    rebuilt.with_suffix(".zip").rename(rebuilt)

    def run(path):
        with PlantFMU(path, {"initial_joint_angle_1": 0.7}) as plant:
            plant.set_motor_torques([0.3, 0.1, 0.0, 0.05])
            for _ in range(100):
                plant.step(1e-3)
            return plant.state()
    np.testing.assert_allclose(run(rebuilt), run(fmu), rtol=1e-9, atol=1e-12)


def test_compiler_warnings_fail_the_build(config, tmp_path, monkeypatch):
    sources = tmp_path / "fmu"
    shutil.copytree(build.FMU_SOURCES, sources)
    model_c = sources / "model.c"
    model_c.write_text(model_c.read_text() + "\nstatic int unused_helper(int x) { return x; }\n")
    monkeypatch.setattr(build, "FMU_SOURCES", sources)
    with pytest.raises(BeltarmError, match=r"gcc failed(.|\n)*unused"):
        build_fmu(config, output=tmp_path / "broken.fmu")
    assert not (tmp_path / "broken.fmu").exists()


def test_ensure_fmu_caches_and_rebuilds_on_change(config, tmp_path, monkeypatch):
    first = ensure_fmu(config, cache_dir=tmp_path)
    assert first.name == f"beltarm-{config.description_hash[:12]}.fmu"
    stamp = first.stat().st_mtime_ns
    assert ensure_fmu(config, cache_dir=tmp_path) == first and first.stat().st_mtime_ns == stamp
    guid = read_model_description(str(first)).guid

    sources = tmp_path / "fmu-edited"  # a changed C source must give a new build
    shutil.copytree(build.FMU_SOURCES, sources)
    (sources / "model.c").write_text((sources / "model.c").read_text() + "\n/* edited */\n")
    monkeypatch.setattr(build, "FMU_SOURCES", sources)
    again = ensure_fmu(config, cache_dir=tmp_path)
    assert again == first and read_model_description(str(again)).guid != guid

    first.write_bytes(b"not a zip")  # a damaged cache entry is rebuilt
    assert validate_fmu(str(ensure_fmu(config, cache_dir=tmp_path))) == []


def test_other_arm_description_gets_its_own_fmu(write_config, tmp_path):
    from beltarmd.description.config import load_config

    def stiffer(data):
        data["belt_chains"][0]["stages"][0]["kappa_N"] *= 2
    cfg = load_config(write_config(stiffer))
    path = ensure_fmu(cfg, cache_dir=tmp_path)
    assert path.name == f"beltarm-{cfg.description_hash[:12]}.fmu"
    k1 = float({v.name: v for v in read_model_description(str(path)).modelVariables}["belt_stiffness_1"].start)
    from beltarmd.model.arm import load_arm
    assert k1 == pytest.approx(load_arm(cfg).K_mu[0], rel=1e-12)
    assert k1 > load_arm().K_mu[0]


def test_bad_build_requests_are_user_errors(config, tmp_path):
    with pytest.raises(BeltarmError, match=r"\.fmu"):
        build_fmu(config, output=tmp_path / "plant.zip")
    with pytest.raises(BeltarmError, match="payload"):
        build_fmu(config, payload_kg=-1.0, output=tmp_path / "plant.fmu")
    assert not (tmp_path / "plant.fmu").exists()

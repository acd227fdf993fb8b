"""The plant: an FMI 2.0 Co-Simulation FMU of the compliant arm (C sources in fmu/), built from the
arm description. ``build_fmu`` builds one; ``ensure_fmu`` returns a cached build for a config."""
from .build import build_fmu, ensure_fmu
from .variables import plant_variables, value_references

__all__ = ["build_fmu", "ensure_fmu", "plant_variables", "value_references"]

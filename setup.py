"""The compiled iLQR kernels (beltarmd/planning/_kernels.cpp): plain C++17, no dependency beyond Python's
headers, built for the machine pip runs on: with AVX2 where its CPU has it (the dual numbers' arithmetic
in 4-wide registers; no FMA contraction, so the results are the same to the bit). Everything else is in
pyproject.toml."""
from setuptools import Extension, setup


def _vector_flags() -> list[str]:
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line.split() for line in f if line.startswith("flags")), [])
    except OSError:
        return []
    return ["-mavx2"] if "avx2" in flags else []


setup(ext_modules=[Extension("beltarmd.planning._kernels", ["beltarmd/planning/_kernels.cpp"],
                             language="c++", extra_compile_args=["-O3", "-std=c++17", *_vector_flags()])])

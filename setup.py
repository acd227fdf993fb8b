"""The compiled iLQR kernels (beltarmd/planning/_kernels.cpp): plain C++17, no dependency beyond Python's
headers. Everything else is in pyproject.toml."""
from setuptools import Extension, setup

setup(ext_modules=[Extension("beltarmd.planning._kernels", ["beltarmd/planning/_kernels.cpp"],
                             language="c++", extra_compile_args=["-O3", "-std=c++17"])])

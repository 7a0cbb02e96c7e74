"""Build of pfd's compiled inner loops (Cython); everything else is in pyproject.toml."""

from Cython.Build import cythonize
from setuptools import Extension, setup

# No fused multiply-adds: the kernels round as the array code they replace, on every machine.
FLAGS = ["-O3", "-ffp-contract=off"]

setup(
    ext_modules=cythonize(
        [
            Extension("pfd.perception.kernels", ["pfd/perception/kernels.pyx"], extra_compile_args=FLAGS),
            Extension("pfd.sim_drivers.raycast_kernels", ["pfd/sim_drivers/raycast_kernels.pyx"], extra_compile_args=FLAGS),
        ],
        compiler_directives={"language_level": "3"},
    )
)

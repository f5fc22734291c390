"""The compiled part of rigctl, the warm Riccati solve (rigctl/control/_riccati.pyx);
everything else is declared in pyproject.toml. ``-ffp-contract=off``: no fused
multiply-adds, so the kernel rounds every product and sum as written, on any x86-64."""

import numpy
from Cython.Build import cythonize
from setuptools import Extension, setup

setup(
    ext_modules=cythonize(
        [
            Extension(
                "rigctl.control._riccati",
                ["rigctl/control/_riccati.pyx"],
                include_dirs=[numpy.get_include()],
                define_macros=[("NPY_NO_DEPRECATED_API", "NPY_1_7_API_VERSION")],
                extra_compile_args=["-O2", "-ffp-contract=off"],
            )
        ],
        compiler_directives={"language_level": "3"},
    )
)

"""The compiled parts of rigctl: the Riccati solves (rigctl/control/_riccati.pyx), the
observer's tick (rigctl/control/_observer.pyx), the PI design's tick
(rigctl/control/_feedback.pyx) and the virtual plant's equations (virtual_rig/_plant.pyx);
everything else is declared in pyproject.toml.
``-ffp-contract=off``: no fused multiply-adds, so the kernels round every product and sum as
written, on any x86-64."""

import numpy
from Cython.Build import cythonize
from setuptools import Extension, setup

KERNELS = [
    ("rigctl.control._riccati", "rigctl/control/_riccati.pyx"),
    ("rigctl.control._observer", "rigctl/control/_observer.pyx"),
    ("rigctl.control._feedback", "rigctl/control/_feedback.pyx"),
    ("virtual_rig._plant", "virtual_rig/_plant.pyx"),
]

setup(
    ext_modules=cythonize(
        [
            Extension(
                name,
                [source],
                include_dirs=[numpy.get_include()],
                define_macros=[("NPY_NO_DEPRECATED_API", "NPY_1_7_API_VERSION")],
                extra_compile_args=["-O2", "-ffp-contract=off"],
                libraries=["m"],
            )
            for name, source in KERNELS
        ],
        compiler_directives={"language_level": "3"},
        build_dir="build",  # the generated C beside the objects, not in the tree
    )
)

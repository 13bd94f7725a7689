"""The compiled kernels (``vtwam_gym/_kernels.c``, CPython's C API and MuJoCo's headers); the rest is in pyproject.toml.

The extension is optional: without a C compiler the install goes on and ``vtwam_gym`` runs the same models in
numpy (``vtwam_gym.numerics.native_kernels()`` tells which).  No fused multiply-adds (``-ffp-contract=off``), so
every instruction-set version of the kernels rounds the same way.  ``-fno-math-errno`` lets loops with a square
root vectorise (sqrt then no longer sets errno, which nothing reads; its results are the same).

Where the mujoco package is importable at build time (pyproject.toml's build requirements pin the version the
package runs with), its C headers compile the kernels that call MuJoCo from C (the control step's kinematics and
physics substeps, ``VTWAM_MUJOCO_HEADERS``); they bind to the loaded libmujoco at run time and only where it is
the headers' version (``vtwam_gym.numerics.MUJOCO_CALLS``).
"""

import os

from setuptools import Extension, setup


def _mujoco_include_dirs() -> list[str]:
    """MuJoCo's header directory from the mujoco package, or none where it is not importable or lacks them."""
    try:
        import mujoco
    except ImportError:
        return []
    include = os.path.join(os.path.dirname(mujoco.__file__), "include")
    return [include] if os.path.isfile(os.path.join(include, "mujoco", "mujoco.h")) else []


mujoco_include = _mujoco_include_dirs()

setup(
    ext_modules=[
        Extension(
            "vtwam_gym._kernels",
            sources=["vtwam_gym/_kernels.c"],
            include_dirs=mujoco_include,
            define_macros=[("VTWAM_MUJOCO_HEADERS", "1")] if mujoco_include else [],
            extra_compile_args=["-O3", "-ffp-contract=off", "-fno-math-errno", "-Wno-psabi"],
            optional=True,
        )
    ]
)

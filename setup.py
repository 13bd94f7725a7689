"""The compiled kernels (``vtwam_gym/_kernels.c``, CPython's C API only); everything else is in pyproject.toml.

The extension is optional: without a C compiler the install goes on and ``vtwam_gym`` runs the same models in
numpy (``vtwam_gym.numerics.native_kernels()`` tells which).  No fused multiply-adds (``-ffp-contract=off``), so
every instruction-set version of the kernels rounds the same way.  ``-fno-math-errno`` lets loops with a square
root vectorise (sqrt then no longer sets errno, which nothing reads; its results are the same).
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "vtwam_gym._kernels",
            sources=["vtwam_gym/_kernels.c"],
            extra_compile_args=["-O3", "-ffp-contract=off", "-fno-math-errno", "-Wno-psabi"],
            optional=True,
        )
    ]
)

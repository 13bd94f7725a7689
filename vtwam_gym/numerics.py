"""The small array operations the control step makes on every call, in their cheapest exact form, and the
loader of the compiled kernels (``vtwam_gym/_kernels.c``) that replace whole chains of them."""

from __future__ import annotations

import math
import os
from types import ModuleType

import numpy as np

DISABLE_KERNELS_VARIABLE = "VTWAM_DISABLE_KERNELS"


def _load_kernels() -> ModuleType | None:
    """The compiled kernels, or None where the install had no C compiler or ``VTWAM_DISABLE_KERNELS=1`` (read
    at import) asks for the numpy implementations."""
    if os.environ.get(DISABLE_KERNELS_VARIABLE, "0") not in ("", "0"):
        return None
    try:
        from vtwam_gym import _kernels
    except ImportError:
        return None
    return _kernels


KERNELS: ModuleType | None = _load_kernels()


_MUJOCO_FUNCTIONS = ("mj_step", "mj_kinematics", "mj_comPos", "mj_jacSite", "_mjPRIVATE_setTlsLogHandler",
                     "_mjPRIVATE_getGlobalLogHandler", "mj_version")


def _bind_mujoco(kernels: ModuleType | None) -> ModuleType | None:
    """:data:`MUJOCO_CALLS`: the kernels bound to the loaded libmujoco, or None."""
    if kernels is None or not hasattr(kernels, "bind_mujoco"):
        return None
    import ctypes
    import glob

    import mujoco

    package = os.path.dirname(mujoco.__file__)
    libraries = sorted(glob.glob(os.path.join(package, "libmujoco.so*")))
    if not libraries or not hasattr(os, "RTLD_NOLOAD"):
        return None
    try:  # RTLD_NOLOAD: the library the mujoco package already loaded, never a second copy
        library = ctypes.CDLL(libraries[0], mode=os.RTLD_NOLOAD | os.RTLD_LAZY)
        addresses = [ctypes.cast(getattr(library, name), ctypes.c_void_p).value for name in _MUJOCO_FUNCTIONS]
    except (OSError, AttributeError):
        return None
    if not kernels.bind_mujoco(*addresses, mujoco.MjModel, mujoco.MjData, mujoco.FatalError):
        return None  # another MuJoCo version than the headers the kernels were compiled with
    return kernels


# The compiled kernels that call MuJoCo and read its structs in place (``simulate``, ``arm_command``,
# ``xense_read``, and ``pair_contacts`` / ``taxel_depths`` given an MjData), bound at import to the functions of the
# libmujoco that the mujoco package loaded (``import vtwam_gym`` has set MUJOCO_GL before); None where they cannot
# be used, and the same calls are then made from Python with the same numbers.  They are used where the kernels
# were compiled with MuJoCo's headers (setup.py), the loaded library exports the functions (the thread-local log
# handler MuJoCo's own bindings catch errors with included) and is the headers' version, so that the struct
# layouts agree.
MUJOCO_CALLS: ModuleType | None = _bind_mujoco(KERNELS)


class KernelChoice:
    """Base of the objects that pick the compiled kernels or numpy at construction (their ``native`` flag).
    Unpickled or copied in a process without the kernels, such an object computes with numpy instead of failing
    on the kernel it was made for (the same model; numpy's rounding)."""

    native: bool

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        if KERNELS is None:
            self.native = False


def native_kernels() -> bool:
    """Whether the compiled kernels are in use (else numpy computes the same models, a few times slower)."""
    return KERNELS is not None


def clip(values, low, high, out: np.ndarray | None = None) -> np.ndarray:
    """``np.clip(values, low, high)``: the same numbers from ``np.minimum(np.maximum(...))``, at a third of
    np.clip's call cost, which the environment pays several times per control step."""
    return np.minimum(np.maximum(values, low, out=out), high, out=out)


def all_finite(values: np.ndarray) -> bool:
    """Whether every entry of a small array is finite.  A finite sum proves it in one cheap pass (a NaN or inf
    entry makes the sum NaN or inf; Python floats overflow to inf without numpy's warning); only a sum that is
    not finite needs the exact element-wise check."""
    return math.isfinite(sum(values.tolist())) or bool(np.isfinite(values).all())


def as_basic_index(indices: list[int]) -> slice | np.ndarray:
    """``indices`` as a slice where they are consecutive (a basic index: cheaper than an index array, and it
    gives views), else as an index array."""
    indices = [int(i) for i in indices]
    if indices == list(range(indices[0], indices[0] + len(indices))):
        return slice(indices[0], indices[0] + len(indices))
    return np.array(indices)


class ArrayViews:
    """Named arrays (or option structs) of a MuJoCo ``MjData`` or ``MjModel``, read once.

    Every attribute read of an ``MjData`` (``data.qpos``, ``data.site_xpos``, ...) builds a new numpy array over
    the same memory: about 1.5 µs with the caches cold after a render, and a control step reads some twenty of
    them.  These views are made once.  Only fixed-size arrays belong here (``data.contact`` and the ``efc_*``
    arrays change size from step to step).  Copying or pickling the holder makes the views again over the
    copied source, so a copied environment never writes into the original's state.

    Args:
        source: the ``MjData`` or ``MjModel``.
        names: the array attributes to hold; a dotted path is held under its name with ``_`` for ``.``
            (``"warning.number"`` as ``warning_number``).
    """

    def __init__(self, source, names: tuple[str, ...]) -> None:
        self._source, self._names = source, tuple(names)
        for name in self._names:
            value = source
            for part in name.split("."):
                value = getattr(value, part)
            setattr(self, name.replace(".", "_"), value)

    @property
    def source(self):
        """The MjData or MjModel viewed."""
        return self._source

    def __getstate__(self) -> dict:
        return {"source": self._source, "names": self._names}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["source"], state["names"])

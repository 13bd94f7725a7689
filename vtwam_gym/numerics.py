"""Views of a MuJoCo ``MjData``'s arrays made once, for the control step's reads."""

from __future__ import annotations


class ArrayViews:
    """Named arrays (or option structs) of a MuJoCo ``MjData`` or ``MjModel``, read once.

    Every attribute read of an ``MjData`` (``data.qpos``, ``data.site_xpos``, ...) builds a new numpy array over
    the same memory (about 1.5 µs with the caches cold after a render), and a control step reads some twenty of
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

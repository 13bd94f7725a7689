"""Small helpers the task files share to build their scenes on the robot's ``MjSpec``."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import mujoco
import numpy as np


def look_at_quat(pos, target, up=(0.0, 0.0, 1.0)) -> list[float]:
    """Quaternion (w, x, y, z) of a MuJoCo camera at ``pos`` looking at ``target`` (cameras look along −z)."""
    pos, target, up = (np.asarray(v, float) for v in (pos, target, up))
    z = pos - target
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.stack([x, y, z], axis=1).reshape(-1))
    return quat.tolist()


def add_scene_camera(spec: mujoco.MjSpec, pos, target, name: str = "scene", fovy: float = 45.0) -> None:
    """A fixed world camera for ``render()`` views."""
    cam = spec.worldbody.add_camera()
    cam.name = name
    cam.pos = list(pos)
    cam.quat = look_at_quat(pos, target)
    cam.fovy = fovy


def add_geom(body, name: str | None = None, **attrs):
    """Add a geom to ``body`` with attributes given as keywords (``type`` as a ``mjtGeom`` name suffix)."""
    geom = body.add_geom()
    if name:
        geom.name = name
    gtype = attrs.pop("type", "box")
    geom.type = getattr(mujoco.mjtGeom, f"mjGEOM_{gtype.upper()}")
    if "size" in attrs:  # MjsGeom.size is always 3-long; unused entries stay 0
        attrs["size"] = list(attrs["size"]) + [0.0] * (3 - len(attrs["size"]))
    for key, value in attrs.items():
        setattr(geom, key, value)
    return geom


def add_mocap_body(spec: mujoco.MjSpec, name: str, pos) -> mujoco.MjsBody:
    """A mocap body (a support, fixture or reader that the disturbances can move) at ``pos`` (3,) [m]."""
    body = spec.worldbody.add_body()
    body.name = name
    body.mocap = True
    body.pos = list(pos)
    return body


def add_stand_post(body, name: str) -> None:
    """A visual-only post (no collisions) under a support, fixture or board: a square column 4 cm wide, 1 m long.

    Square, not round: a box is 12 triangles, a cylinder about 50 in MuJoCo's rendering, and on a software
    rasteriser a wrist frame pays for every triangle even where the post is hidden under the plate
    (``benchmarks/render_cost.py``, variant ``round_scene_geoms``)."""
    add_geom(body, name, type="box", size=[0.02, 0.02, 0.5], pos=[0, 0, -0.516], rgba=[0.3, 0.3, 0.32, 1],
             contype=0, conaffinity=0)


def add_free_tool(spec: mujoco.MjSpec, name: str = "tool") -> mujoco.MjsBody:
    """A free body for a hand-held tool; its geoms are added by the task."""
    body = spec.worldbody.add_body()
    body.name = name
    joint = body.add_freejoint()
    joint.name = f"{name}_free"
    return body


def set_geom_size(model: mujoco.MjModel, geom_id: int, size) -> None:
    """Change a primitive geom's size at run time, keeping its bounding volumes in step (broad phase)."""
    size = np.asarray(size, float)
    model.geom_size[geom_id, : len(size)] = size
    gtype = model.geom_type[geom_id]
    if gtype == mujoco.mjtGeom.mjGEOM_ELLIPSOID or gtype == mujoco.mjtGeom.mjGEOM_BOX:
        half = size[:3]
    elif gtype == mujoco.mjtGeom.mjGEOM_SPHERE:
        half = np.repeat(size[0], 3)
    elif gtype == mujoco.mjtGeom.mjGEOM_CYLINDER:
        half = np.array([size[0], size[0], size[1]])
    elif gtype == mujoco.mjtGeom.mjGEOM_CAPSULE:
        half = np.array([size[0], size[0], size[1] + size[0]])
    else:
        raise ValueError(f"set_geom_size: unsupported geom type {gtype}")
    model.geom_aabb[geom_id] = np.concatenate([np.zeros(3), half])
    if gtype == mujoco.mjtGeom.mjGEOM_BOX:
        rbound = np.linalg.norm(half)
    elif gtype == mujoco.mjtGeom.mjGEOM_CYLINDER:
        rbound = np.hypot(size[0], size[1])
    else:
        rbound = half.max()
    model.geom_rbound[geom_id] = float(rbound)


@dataclass(frozen=True)
class PairContacts:
    """The active contacts between two geom sets in one physics state.

    Attributes:
        positions: (n, 3) contact points [m], world frame.
        normal_forces: (n,) normal contact forces [N].
        penetrations: (n,) overlaps [m] (``−dist``, what MuJoCo's soft contact allows).
    """

    positions: np.ndarray
    normal_forces: np.ndarray
    penetrations: np.ndarray

    def __len__(self) -> int:
        return len(self.normal_forces)

    @classmethod
    def from_touches(cls, touches, penetration: float = 0.0) -> PairContacts:
        """Contacts from ``[(position (3,) [m], normal force [N]), ...]``, all with overlap ``penetration`` [m]
        (for scripted probes and tests of a task's progress rule)."""
        positions = np.array([pos for pos, _ in touches], dtype=float).reshape(-1, 3)
        forces = np.array([force for _, force in touches], dtype=float)
        return cls(positions, forces, np.full(len(forces), float(penetration)))

    @functools.cached_property
    def normal_force(self) -> float:
        """Total normal force [N] (0 without contact; summed once, reward and info both ask)."""
        return float(self.normal_forces.sum())


_NO_CONTACTS = PairContacts(np.zeros((0, 3)), np.zeros(0), np.zeros(0))


class ContactPair:
    """Selects the contacts between two disjoint geom sets ``geoms_a`` and ``geoms_b`` (ids) from
    ``mjData.contact``: one table lookup per contact instead of set tests, because tasks read them every step
    (through :meth:`vtwam_gym.env.VTWAMEnv.contacts`, which reads each pair once per control step)."""

    def __init__(self, model: mujoco.MjModel, geoms_a, geoms_b) -> None:
        geoms_a, geoms_b = np.atleast_1d(geoms_a).astype(int), np.atleast_1d(geoms_b).astype(int)
        if np.intersect1d(geoms_a, geoms_b).size:
            raise ValueError(f"ContactPair: geom sets overlap: {np.intersect1d(geoms_a, geoms_b).tolist()}")
        self.model = model
        self.geoms_a, self.geoms_b = geoms_a, geoms_b
        self._side = np.zeros(model.ngeom, np.int64)  # bit 1: in set a, bit 2: in set b
        self._side[geoms_a] = 1
        self._side[geoms_b] = 2
        # With elliptic cones the first efc row of a contact is its normal force; otherwise ask MuJoCo.
        self._elliptic = model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
        self._force6 = np.zeros(6)

    def read(self, data: mujoco.MjData) -> PairContacts:
        """The active contacts (excluded / inactive ones skipped) between the two sets now."""
        if data.ncon == 0:
            return _NO_CONTACTS
        contacts = data.contact
        side = self._side[contacts.geom]
        hits = np.flatnonzero((side[:, 0] | side[:, 1]) == 3)
        if hits.size == 0:
            return _NO_CONTACTS
        adr = contacts.efc_address[hits]
        if adr.min() < 0:
            hits, adr = hits[adr >= 0], adr[adr >= 0]
        if self._elliptic:
            normal = data.efc_force[adr]
        else:
            normal = np.empty(len(hits))
            for row, c in enumerate(hits):
                mujoco.mj_contactForce(self.model, data, int(c), self._force6)
                normal[row] = self._force6[0]
        return PairContacts(contacts.pos[hits], normal, -contacts.dist[hits])

    def gap(self, data: mujoco.MjData, distmax: float) -> float:
        """The smallest distance [m] between the two sets now, 0 when they touch or overlap, at most ``distmax``
        (MuJoCo's ``mj_geomDistance`` over every pair of their geoms: a few microseconds per pair)."""
        fromto = np.zeros(6)
        nearest = min(mujoco.mj_geomDistance(self.model, data, int(a), int(b), distmax, fromto)
                      for a in self.geoms_a for b in self.geoms_b)
        return max(float(nearest), 0.0)


def mocap_pose(data: mujoco.MjData, mocap_id: int) -> tuple[np.ndarray, np.ndarray]:
    """Current position (3,) [m] and rotation matrix (3, 3) of mocap body ``mocap_id`` in the world."""
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, data.mocap_quat[mocap_id])
    return data.mocap_pos[mocap_id].copy(), mat.reshape(3, 3)

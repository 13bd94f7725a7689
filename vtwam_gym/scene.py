"""Small helpers the task files share to build their scenes on the robot's ``MjSpec``."""

from __future__ import annotations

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
    """A visual-only post (no collisions) under a support, fixture or board: 2 cm radius, 1 m long."""
    add_geom(body, name, type="cylinder", size=[0.02, 0.5], pos=[0, 0, -0.516], rgba=[0.3, 0.3, 0.32, 1],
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


def pair_contacts(model: mujoco.MjModel, data: mujoco.MjData, geom_a: int, geom_b: int) -> list:
    """``(world position (3,) [m], normal force [N], penetration [m])`` of each active contact between geoms
    ``geom_a`` and ``geom_b``; the penetration is ``−dist``, the overlap that MuJoCo's soft contact allows."""
    if data.ncon == 0:
        return []
    geoms = data.contact.geom
    hits = np.flatnonzero(
        ((geoms[:, 0] == geom_a) & (geoms[:, 1] == geom_b)) | ((geoms[:, 1] == geom_a) & (geoms[:, 0] == geom_b))
    )
    out = []
    for c in hits:
        adr = data.contact.efc_address[c]
        if adr >= 0:  # with elliptic cones the first efc row of a contact is its normal force
            out.append((data.contact.pos[c].copy(), float(data.efc_force[adr]), float(-data.contact.dist[c])))
    return out


def mocap_pose(data: mujoco.MjData, mocap_id: int) -> tuple[np.ndarray, np.ndarray]:
    """Current position (3,) [m] and rotation matrix (3, 3) of mocap body ``mocap_id`` in the world."""
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, data.mocap_quat[mocap_id])
    return data.mocap_pos[mocap_id].copy(), mat.reshape(3, 3)

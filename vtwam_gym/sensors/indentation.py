"""Taxel indentation: the penetration depth at every taxel of a pad, the first step of the sim Xense sensor.

MuJoCo's native ``tactile`` sensor reports, at each vertex of a plate mesh, the penetration depth into the geoms
in contact with the plate's body, and two slip speeds.  Its slip channels cost most of its time: at every
penetrating taxel it transforms both bodies' velocities and rotates three frame vectors (34–140 µs per control
step for the two 35×20 pads).  The Xense model uses only the depth, so :class:`TaxelIndentation` computes that
channel alone, with MuJoCo's own arithmetic: the same geoms in the same order, the same transforms and the same
analytic signed distances of the primitives (plane, sphere, capsule, ellipsoid, cylinder, box), operation for
operation.  The depths are the native sensor's bit for bit (``tests/test_indentation.py`` compares them along
every task's rollouts) where MuJoCo is built without fused multiply-adds, as its x86-64 wheels are (the kernel
is compiled with ``-ffp-contract=off``; a MuJoCo built with contraction would round its own sums differently),
in a sixth to a third of its time (``benchmarks/indentation_cost.py``: 9–31 µs against 34–140 µs per control
step, caches as cold as in a step).

The robot therefore carries no native tactile sensor where the compiled kernels are built;
``RobotConfig(native_tactile_sensors=True)`` adds them (to compare, or to see MuJoCo's own taxel shading in its
viewer).  Without the kernels the numpy implementation would cost 4–8 times the native sensor, so there
the robot carries the native sensors by default and :meth:`TaxelIndentation.depths` reads the same depths from
them.

Geoms the native sensor cannot evaluate analytically (height fields, SDF plugins, meshes with an SDF octree)
are refused where they can touch a pad; meshes without an octree are skipped, as the native sensor skips them.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np

from vtwam_gym.numerics import KERNELS, MUJOCO_CALLS, ArrayViews, KernelChoice

_G = mujoco.mjtGeom
SHAPE_SKIPPED = -1  # a geom whose depth is not evaluated (a mesh without an SDF octree, as MuJoCo skips it)
_ANALYTIC_SHAPES = {int(t) for t in (_G.mjGEOM_PLANE, _G.mjGEOM_SPHERE, _G.mjGEOM_CAPSULE, _G.mjGEOM_ELLIPSOID,
                                     _G.mjGEOM_CYLINDER, _G.mjGEOM_BOX)}


class TaxelIndentation(KernelChoice):
    """Penetration depths (P, N) [m] at the N vertices of P plate geoms.

    Args:
        model: compiled model.
        plate_geoms: (P,) ids of mesh geoms whose vertices are the taxels (e.g. ``{side}_pad_surface``).
        vertex_order: (P, N) the vertex index of each output taxel, per plate (None: the mesh's own order).
        native: the compiled kernel (``taxel_depths`` in ``vtwam_gym/_kernels.c``) or not: then the model's
            native tactile sensors on the plates where it has them (their sensordata, from the last ``mj_step`` or
            ``mj_forward`` with sensors on), else numpy.  All three give the same bits.  None: the kernel where it
            was built.

    Raises:
        ValueError: a plate is not a mesh geom, the plates' meshes differ in size, or a geom that can touch a
            plate's body has no analytic distance (height field, SDF plugin, mesh with an octree).
    """

    def __init__(self, model: mujoco.MjModel, plate_geoms: Sequence[int], vertex_order: np.ndarray | None = None,
                 native: bool | None = None) -> None:
        if native and KERNELS is None:
            raise ValueError("TaxelIndentation(native=True) needs the compiled kernels, which this install lacks")
        self.native = KERNELS is not None if native is None else bool(native)
        self.model = model
        self.plate_geoms = np.array([int(g) for g in plate_geoms], dtype=np.int64)
        self.vertices = _plate_vertices(model, self.plate_geoms, vertex_order)  # (P, N, 3) float64
        # The kernel's copy: x, y, z rows (P, 3, N) in float32, the mesh's own values (exact either way), half
        # the memory of float64; and each plate's reach, the largest |vertex| [m] (a bound for skipping geoms).
        self._vertex_rows = np.ascontiguousarray(self.vertices.transpose(0, 2, 1), dtype=np.float32)
        self._reach = np.sqrt((self.vertices**2).sum(axis=2)).max(axis=1)
        self.geom_weld = np.ascontiguousarray(model.body_weldid[model.geom_bodyid], dtype=np.int64)
        self.geom_shape = _geom_shapes(model, self.geom_weld[self.plate_geoms])
        self._model_arrays = ArrayViews(model, ("geom_size",))
        self._arrays: ArrayViews | None = None
        self.native_sensor_index = _native_sensor_depth_index(model, self.plate_geoms, vertex_order)  # or None

    @property
    def kernel_geometry(self) -> tuple[np.ndarray, ...]:
        """The compiled kernel's fixed arguments: ``geom_weld``, ``geom_shape``, ``plate_geoms``, each plate's
        reach [m] and the vertex rows (P, 3, N) float32 (``xense_read`` in ``vtwam_gym/_kernels.c``)."""
        return self.geom_weld, self.geom_shape, self.plate_geoms, self._reach, self._vertex_rows

    @property
    def shape(self) -> tuple[int, int]:
        """(plates, taxels per plate)."""
        return self.vertices.shape[:2]

    def depths(self, data: mujoco.MjData, out: np.ndarray | None = None) -> np.ndarray:
        """The depths (P, N) [m] ≥ 0 of ``data``'s current contacts (positions from its last kinematics), into
        ``out`` (float64, C-contiguous) if given."""
        if out is None:
            out = np.empty(self.shape)
        if not self.native:
            rows = out.reshape(self.shape)  # (a view: out is C-contiguous, as the kernel requires too)
            if self.native_sensor_index is not None:
                np.take(data.sensordata, self.native_sensor_index, out=rows)
            else:
                rows[...] = self.depths_numpy(data)
            return out
        arrays = self._arrays
        if arrays is None or arrays.source is not data:
            arrays = self._arrays = ArrayViews(data, ("geom_xpos", "geom_xmat"))
        contacts = data if MUJOCO_CALLS is not None else data.contact.geom  # (in place: no view made)
        KERNELS.taxel_depths(contacts, self.geom_weld, self.geom_shape, self._model_arrays.geom_size,
                             arrays.geom_xpos, arrays.geom_xmat, self.plate_geoms, self._reach, self._vertex_rows,
                             out)
        return out

    def depths_numpy(self, data: mujoco.MjData) -> np.ndarray:
        """:meth:`depths` in numpy, vectorised over the taxels (the reference of the kernel)."""
        out = np.zeros(self.shape)
        contact_geoms = data.contact.geom.tolist()
        for p, plate in enumerate(self.plate_geoms.tolist()):
            plate_pos, plate_mat = data.geom_xpos[plate], data.geom_xmat[plate]
            vx, vy, vz = self.vertices[p].T
            world = [plate_mat[3 * r] * vx + plate_mat[3 * r + 1] * vy + plate_mat[3 * r + 2] * vz + plate_pos[r]
                     for r in range(3)]
            for geom in touching_geoms(contact_geoms, self.geom_weld, self.geom_weld[plate]):
                shape = int(self.geom_shape[geom])
                if shape == SHAPE_SKIPPED:
                    continue
                pos, mat = data.geom_xpos[geom], data.geom_xmat[geom]
                offset = [world[r] - pos[r] for r in range(3)]
                local = [mat[r] * offset[0] + mat[3 + r] * offset[1] + mat[6 + r] * offset[2] for r in range(3)]
                dist = _lesser(signed_distance_numpy(shape, self.model.geom_size[geom], local), 0.0)
                np.copyto(out[p], -dist, where=dist != 0)
        return out


def touching_geoms(contact_geoms: list[list[int]], geom_weld: np.ndarray, weld: int) -> list[int]:
    """The other geom of every contact (pairs of geom ids) that involves weld body ``weld``, once each, in the
    order the contacts first name them (the native sensor's order)."""
    found: list[int] = []
    for first, second in contact_geoms:
        if first < 0 or second < 0:  # (a flex contact; the kernel refuses it too)
            raise ValueError(f"contact between geoms ({first}, {second}): taxel depths take geom contacts only")
        for own, other in ((first, second), (second, first)):
            if geom_weld[own] == weld and other not in found:
                found.append(other)
    return found


def signed_distance_numpy(shape: int, size: np.ndarray, x: list[np.ndarray]) -> np.ndarray:
    """Signed distance [m] (negative inside) of points ``x`` = [x, y, z] (arrays, the geom's frame) to a primitive
    of mjtGeom ``shape`` and half-sizes ``size``: MuJoCo's SDF of each primitive, element for element as the
    compiled kernel (``signed_distance`` in ``vtwam_gym/_kernels.c``) computes it."""
    x0, x1, x2 = x
    if shape == _G.mjGEOM_PLANE:
        return x2.copy()
    if shape == _G.mjGEOM_SPHERE:
        return _norm3(x0, x1, x2) - size[0]
    if shape == _G.mjGEOM_CAPSULE:
        along = np.where(x2 < -size[1], -size[1], np.where(x2 > size[1], size[1], x2))
        return _norm3(x0, x1, x2 - along) - size[0]
    if shape == _G.mjGEOM_ELLIPSOID:
        a = [x0 / size[0], x1 / size[1], x2 / size[2]]
        k0 = _norm3(*a)
        k1 = _norm3(a[0] / size[0], a[1] / size[1], a[2] / size[2])
        return k0 * (k0 - 1.0) / k1
    if shape == _G.mjGEOM_CYLINDER:
        radial = np.sqrt(x0 * x0 + x1 * x1) - size[0]
        axial = np.abs(x2) - size[1]
        out_r, out_a = _greater(radial, 0.0), _greater(axial, 0.0)
        return _lesser(_greater(radial, axial), 0.0) + np.sqrt(out_r * out_r + out_a * out_a)
    if shape == _G.mjGEOM_BOX:
        return _box_distance(size, x0, x1, x2)
    raise ValueError(f"no analytic signed distance for geom type {shape}")


def _box_distance(size: np.ndarray, x0: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Outside: the Euclidean distance.  Inside: MuJoCo's field that turns from radial at the centre to the face
    normals at the faces, scaled to meet the surface."""
    x = (x0, x1, x2)
    a = [np.abs(x[k]) - size[k] for k in range(3)]
    outside = (a[0] >= 0) | (a[1] >= 0) | (a[2] >= 0)
    b = [_greater(a[k], 0.0) for k in range(3)]
    outer = _norm3(*b) + _lesser(_greater(a[0], _greater(a[1], a[2])), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):  # (the inner branch is kept only inside, where a < 0)
        field = [-size[k] / a[k] for k in range(3)]
        inverse = 1 / _norm3(*field)
        field = [np.where(x[k] < 0, -1.0, 1.0) * (field[k] * inverse) for k in range(3)]
        t = [-a[k] / np.abs(field[k]) for k in range(3)]
        inner = -_lesser(t[0], _lesser(t[1], t[2])) * _norm3(*field)
    return np.where(outside, outer, inner)


def _norm3(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    return np.sqrt(x * x + y * y + z * z)


def _lesser(a, b):
    """mju_min, element-wise: ``a < b ? a : b``."""
    return np.where(a < b, a, b)


def _greater(a, b):
    """mju_max, element-wise: ``a > b ? a : b``."""
    return np.where(a > b, a, b)


def plate_mesh(model: mujoco.MjModel, geom: int) -> int:
    """The mesh id of taxel plate geom ``geom``; ValueError unless it is a mesh geom (its vertices are the taxels)."""
    if model.geom_type[geom] != _G.mjGEOM_MESH:
        raise ValueError(f"taxel plate geom {model.geom(geom).name!r} must be a mesh geom (its vertices are the "
                         f"taxels), got type {mujoco.mjtGeom(model.geom_type[geom]).name}")
    return int(model.geom_dataid[geom])


def _plate_vertices(model: mujoco.MjModel, plate_geoms: np.ndarray, vertex_order: np.ndarray | None) -> np.ndarray:
    """(P, N, 3) float64 vertices of each plate's mesh in its geom's frame (float32 as MuJoCo stores them)."""
    plates = []
    for p, geom in enumerate(plate_geoms.tolist()):
        mesh = plate_mesh(model, geom)
        start, count = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
        verts = model.mesh_vert[start : start + count].astype(np.float64)
        plates.append(verts if vertex_order is None else verts[np.asarray(vertex_order[p])])
    if len({len(v) for v in plates}) != 1:
        raise ValueError(f"the taxel plates must have the same number of vertices, got {[len(v) for v in plates]}")
    return np.ascontiguousarray(np.stack(plates))


def _native_sensor_depth_index(model: mujoco.MjModel, plate_geoms: np.ndarray,
                               vertex_order: np.ndarray | None) -> np.ndarray | None:
    """(P, N) sensordata indices of each plate's depths in the model's native tactile sensors (their first N
    values, in mesh vertex order), or None unless every plate has one."""
    rows = []
    for p, geom in enumerate(plate_geoms.tolist()):
        mesh = model.geom_dataid[geom]
        # (one on this plate's own mesh, reporting its raw values: no cutoff, no noise)
        sensors = [s for s in range(model.nsensor)
                   if model.sensor_type[s] == mujoco.mjtSensor.mjSENS_TACTILE and model.sensor_refid[s] == geom
                   and model.sensor_objid[s] == mesh and model.sensor_dim[s] == 3 * model.mesh_vertnum[mesh]
                   and model.sensor_cutoff[s] == 0 and model.sensor_noise[s] == 0]
        if not sensors:
            return None
        order = np.arange(model.mesh_vertnum[model.geom_dataid[geom]]) if vertex_order is None else vertex_order[p]
        rows.append(model.sensor_adr[sensors[0]] + np.asarray(order))
    return np.stack(rows).astype(np.intp)


def _geom_shapes(model: mujoco.MjModel, plate_welds: np.ndarray) -> np.ndarray:
    """mjtGeom of every geom, SHAPE_SKIPPED for meshes without an octree (and for geoms without an analytic
    distance that touch no plate); ValueError for a geom with no analytic distance that can collide with the weld
    body of a plate other than its own (a geom on one finger can touch the other finger's pad)."""
    shapes = np.array(model.geom_type, dtype=np.int64)
    geom_weld = model.body_weldid[model.geom_bodyid]
    explicit = {frozenset(p) for p in zip(model.pair_geom1.tolist(), model.pair_geom2.tolist(), strict=True)}
    refused = []
    for geom in range(model.ngeom):
        if shapes[geom] in _ANALYTIC_SHAPES:
            continue
        if shapes[geom] == _G.mjGEOM_MESH and model.mesh_octadr[model.geom_dataid[geom]] == -1:
            shapes[geom] = SHAPE_SKIPPED
            continue
        others = np.flatnonzero(np.isin(geom_weld, [w for w in plate_welds.tolist() if w != geom_weld[geom]]))
        if any(_can_collide(model, geom, other, explicit) for other in others.tolist()):
            refused.append(f"{model.geom(geom).name or geom} ({mujoco.mjtGeom(shapes[geom]).name})")
        shapes[geom] = SHAPE_SKIPPED
    if refused:
        raise ValueError(f"geoms that can touch a tactile pad need an analytic signed distance (plane, sphere, "
                         f"capsule, ellipsoid, cylinder, box or a mesh without an SDF octree); got {refused}")
    return shapes


def _can_collide(model: mujoco.MjModel, a: int, b: int, explicit: set[frozenset]) -> bool:
    """Whether geoms ``a`` and ``b`` pass MuJoCo's contype/conaffinity filter or form an explicit pair."""
    contype, conaffinity = model.geom_contype, model.geom_conaffinity
    filtered = (contype[a] & conaffinity[b]) or (contype[b] & conaffinity[a])
    return bool(filtered) or frozenset((a, b)) in explicit

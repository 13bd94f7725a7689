"""The simulated Xense sensor: a 35×20 grid of 3-D gel-surface deformation vectors, a force field and a
6-D resultant per finger pad, computed once per control step.

Model, per pad (pad frame: x along the finger, y across it, z into the gel; see :mod:`vtwam_gym.robot`):

1. **Normal indentation** ``d ≥ 0`` at each taxel (a vertex of a ``builtin="plate"`` mesh): the raw penetration
   depth of the touching geoms there, from MuJoCo's ``tactile`` sensor on the plate (its depth channel; the
   robot carries one per pad, ``{side}_tactile``).  Clipped at the gel thickness.
2. **Elastomer coupling**: the gel spreads a point load into a smooth bump and is clamped at its frame.
   ``dz = (I − ℓ²∇²)⁻¹ d`` with zero (clamped) border — a screened-Poisson smoothing with spread length ℓ,
   solved exactly in the sine basis of the Dirichlet Laplacian (four small matrix products).  The
   incompressible gel bulges outward around an indentation: a lateral displacement ``−ν h ∇dz``.
3. **Signed shear**: the tangential force that the touching object exerts on the pad (from
   ``mjData.efc_force`` of the pad's contacts, rotated into the pad frame) is spread over the taxels in
   proportion to the local pressure ``dz`` and divided by the per-taxel shear stiffness ``G·A/h``.  MuJoCo's
   friction cone gives stick (shear holds under a static tangential load) and slip (shear capped at μ·Fn).
   (MuJoCo's tactile sensor also reports unsigned slip speeds, not displacements; the model does not use them.)
4. **Imperfections** (all off by default, seeded per episode): white noise, per-episode gain and bias,
   dead taxels, and a latency of whole frames.

Outputs (:class:`XenseReading`): ``deformation`` (35, 20, 3) mm as ``[dx, dy, dz]``; ``force`` (35, 20, 3) N,
the per-taxel traction force; ``resultant`` (6,) ``[Fx, Fy, Fz, Mx, My, Mz]`` in N and N·m about the pad
centre, in the pad frame.  Sign convention: the force is the one the object exerts *on* the pad, so pressing
gives ``Fz > 0, dz > 0`` and an object dragged toward +x gives ``Fx > 0, dx > 0``.

Cost: the environment reads the sensor after the last physics substep of a control step (MuJoCo's sensors,
here the pads' tactile and contact sensors, are disabled with ``mjDSBL_SENSOR`` in the others), so the depth,
the contact forces and the field are computed once per control step and describe the same instant.
:class:`XensePads` evaluates both fingers in one vectorised numpy pass.  Times:
``benchmarks/env_throughput.py --breakdown`` (``_read_tactile``).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, replace

import mujoco
import numpy as np


@dataclass(frozen=True)
class XenseConfig:
    """Parameters of the sim Xense sensor, with units.

    Attributes:
        rows, cols: taxel grid (35 along the finger, 20 across).
        pitch_mm: taxel spacing [mm].
        gel_thickness_mm: elastomer thickness [mm]; indentation is clipped at it.
        spread_mm: screened-Poisson spread length ℓ of the elastomer coupling [mm].
        poisson_ratio: lateral bulge gain ν (≈ 0.5 for an incompressible silicone).
        shear_modulus_mpa: gel shear modulus G [MPa = N/mm²]; the shear stiffness of one taxel is G·A/h.
        contact_threshold_mm: ``dz`` above which a taxel counts as in contact (used by ``in_contact``).
        noise_std_mm: white noise on every channel, per frame [mm].
        gain_std: per-episode multiplicative gain jitter (gain = 1 + N(0, gain_std)), per pad.
        bias_std_mm: per-episode additive bias per pad and channel [mm].
        dead_taxel_fraction: fraction of taxels that read zero for the whole episode.
        latency_frames: the reading returned is this many control steps old.
    """

    rows: int = 35
    cols: int = 20
    pitch_mm: float = 0.8
    gel_thickness_mm: float = 2.0
    spread_mm: float = 0.8
    poisson_ratio: float = 0.5
    shear_modulus_mpa: float = 0.05
    contact_threshold_mm: float = 0.05
    noise_std_mm: float = 0.0
    gain_std: float = 0.0
    bias_std_mm: float = 0.0
    dead_taxel_fraction: float = 0.0
    latency_frames: int = 0

    def __post_init__(self) -> None:
        for name in ("pitch_mm", "gel_thickness_mm", "shear_modulus_mpa"):
            if getattr(self, name) <= 0:
                raise ValueError(f"XenseConfig.{name} must be positive, got {getattr(self, name)}")
        for name in ("spread_mm", "noise_std_mm", "gain_std", "bias_std_mm", "poisson_ratio"):
            if getattr(self, name) < 0:
                raise ValueError(f"XenseConfig.{name} must be non-negative, got {getattr(self, name)}")
        if not 0.0 <= self.dead_taxel_fraction < 1.0:
            raise ValueError(f"XenseConfig.dead_taxel_fraction must be in [0, 1), got {self.dead_taxel_fraction}")
        if self.latency_frames < 0 or int(self.latency_frames) != self.latency_frames:
            raise ValueError(f"XenseConfig.latency_frames must be a non-negative integer, got {self.latency_frames}")

    @property
    def taxel_shear_stiffness(self) -> float:
        """Shear stiffness of one taxel's gel column, G·A/h [N/mm]."""
        return self.shear_modulus_mpa * self.pitch_mm**2 / self.gel_thickness_mm

    def with_imperfections(self, **changes) -> XenseConfig:
        """A copy with some fields changed (e.g. ``noise_std_mm=0.02``)."""
        return replace(self, **changes)


@dataclass
class XenseReading:
    """One frame of the sensor: ``deformation`` (..., rows, cols, 3) mm, ``force`` (..., rows, cols, 3) N,
    ``resultant`` (..., 6) [N, N·m], all in each pad's frame.  :class:`XenseSensor` gives one pad (no leading
    axis); :class:`XensePads` gives all its pads along a leading pad axis."""

    deformation: np.ndarray
    force: np.ndarray
    resultant: np.ndarray

    @classmethod
    def zeros(cls, rows: int, cols: int, pads: int | None = None) -> XenseReading:
        lead = () if pads is None else (pads,)
        return cls(np.zeros(lead + (rows, cols, 3)), np.zeros(lead + (rows, cols, 3)), np.zeros(lead + (6,)))

    def pad(self, index: int) -> XenseReading:
        """The reading of one pad (views) out of a multi-pad reading."""
        return XenseReading(self.deformation[index], self.force[index], self.resultant[index])


class ElastomerFilter:
    """Exact solver of ``(I − ℓ²∇²) u = d`` on a (rows, cols) grid with zero Dirichlet border.

    The 5-point Dirichlet Laplacian is diagonal in the discrete sine basis, so the solve is
    ``U_r (F ∘ (U_rᵀ d U_c)) U_cᵀ`` with a precomputed filter F.  The operator is the inverse of an M-matrix:
    non-negative, with row sums ≤ 1, so a depth field in [0, h] gives a smoothed field in [0, h].

    Args:
        rows, cols: grid shape.
        spread_taxels: spread length ℓ in taxels.
        spacing: grid spacing (e.g. mm) of the gradients that :meth:`with_gradient` returns.
        gradient_gain: factor on those gradients (the sensor uses −ν h: the bulge displacement itself).
    """

    def __init__(self, rows: int, cols: int, spread_taxels: float, spacing: float = 1.0,
                 gradient_gain: float = 1.0) -> None:
        self.basis_r, eig_r = _dirichlet_sine_basis(rows)
        self.basis_c, eig_c = _dirichlet_sine_basis(cols)
        self.filter = 1.0 / (1.0 + spread_taxels**2 * (eig_r[:, None] + eig_c[None, :]))
        self.shape = (rows, cols)
        # The central-difference gradients of u are linear in the spectrum too (D_r U_r S U_cᵀ and
        # U_r S (D_c U_c)ᵀ): stacking the synthesis matrices gives u and both gradients from one product.
        d_rows = gradient_gain * central_difference_matrix(rows, spacing)
        d_cols = gradient_gain * central_difference_matrix(cols, spacing)
        self._synthesis_r = np.vstack([self.basis_r, d_rows @ self.basis_r])
        self._synthesis_c = np.hstack([self.basis_c.T, (d_cols @ self.basis_c).T])

    def __call__(self, field: np.ndarray) -> np.ndarray:
        """Smooth ``field`` (..., rows, cols) over its last two axes; returns the same shape."""
        spectrum = self.basis_r.T @ field @ self.basis_c
        return self.basis_r @ (self.filter * spectrum) @ self.basis_c.T

    def with_gradient(self, field: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The smoothed field ``u`` and its central-difference gradients ``∂u/∂row``, ``∂u/∂col`` (per
        ``spacing``, zero beyond the border, times ``gradient_gain``), each (..., rows, cols) (views of one
        stacked product)."""
        rows, cols = self.shape
        spectrum = self.filter * (self.basis_r.T @ field @ self.basis_c)
        fields = self._synthesis_r @ spectrum @ self._synthesis_c  # (..., 2·rows, 2·cols)
        return fields[..., :rows, :cols], fields[..., rows:, :cols], fields[..., :rows, cols:]


def central_difference_matrix(n: int, spacing: float) -> np.ndarray:
    """(n, n) matrix ``D`` with ``(D f)[i] = (f[i+1] − f[i−1]) / (2·spacing)`` and ``f = 0`` beyond both ends
    (the gel is clamped at its frame)."""
    return (np.eye(n, k=1) - np.eye(n, k=-1)) / (2.0 * spacing)


def _dirichlet_sine_basis(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal eigenvectors (n, n) and eigenvalues (n,) of the 1-D Dirichlet Laplacian −∂² (unit grid)."""
    k = np.arange(1, n + 1)
    idx = np.arange(1, n + 1)
    basis = np.sqrt(2.0 / (n + 1)) * np.sin(np.pi * np.outer(idx, k) / (n + 1))
    eig = 2.0 - 2.0 * np.cos(np.pi * k / (n + 1))
    return basis, eig


_NEXT_AXIS, _PREVIOUS_AXIS = np.array([1, 2, 0]), np.array([2, 0, 1])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (n, 3) arrays, ``a[y] b[z] − a[z] b[y]`` and its cyclic shifts (np.cross costs
    ten times more on a few rows, and an einsum over the Levi-Civita symbol a third more)."""
    return a[:, _NEXT_AXIS] * b[:, _PREVIOUS_AXIS] - a[:, _PREVIOUS_AXIS] * b[:, _NEXT_AXIS]


class XensePads:
    """The sim Xense sensors of several pads, evaluated together in one vectorised pass.

    All arrays carry a leading pad axis in the order of ``sides``.  The environment reads both fingers with
    one ``XensePads(model, ("left", "right"))``: each step of the model is one numpy call for all pads, not
    one per pad.

    Args:
        model: compiled model with, for each side, geoms ``{side}_pad`` (collision) and ``{side}_pad_surface``
            (taxel plate: a mesh with one vertex per taxel), site ``{side}_pad_frame`` and a contact sensor
            ``{side}_pad_contact`` and a tactile sensor ``{side}_tactile`` on the plate
            (:func:`vtwam_gym.robot.pad_sensors_xml`).
        sides: the pads, e.g. ``("left", "right")``.
        config: sensor parameters, shared by the pads.
    """

    def __init__(self, model: mujoco.MjModel, sides: tuple[str, ...] = ("left", "right"),
                 config: XenseConfig | None = None) -> None:
        if not sides:
            raise ValueError("XensePads needs at least one side")
        self.model = model
        self.sides = tuple(sides)
        self._config: XenseConfig | None = None
        self.config = config or XenseConfig()
        cfg = self.config
        self.pad_geoms = np.array([model.geom(f"{side}_pad").id for side in self.sides])
        self.frame_sites = np.array([model.site(f"{side}_pad_frame").id for side in self.sides])
        n_taxel = cfg.rows * cfg.cols
        depth_index, contact_index, xy = [], [], []
        for side, site in zip(self.sides, self.frame_sites, strict=True):
            plate = _taxel_plate(model, side, n_taxel, cfg)
            order, taxel_xy_mm = _taxel_order(model, plate, int(site), cfg)
            # The plate's depths in row-major pad order (row along x, col along y): the first N values of its
            # tactile sensor are the depths at the mesh's vertices.
            depth_index.append(_tactile_sensor_address(model, side, plate) + order)
            contact_index.append(_pad_contact_sensor_address(model, side) + np.arange(_PAD_CONTACT_DIM))
            xy.append(taxel_xy_mm)
        self._depth_index = np.stack(depth_index).reshape(self.n_pads, cfg.rows, cfg.cols)  # into sensordata
        self._contact_index = np.stack(contact_index)  # (P, 10) into sensordata
        self.taxel_xy_mm = np.stack(xy)  # (P, rows, cols, 2), taxel centres in each pad's frame
        self.reset(np.random.default_rng(0))

    @property
    def config(self) -> XenseConfig:
        """The sensor parameters.  A new config may change the gel and the imperfections; the taxel layout
        (``rows``, ``cols``, ``pitch_mm``) is the model's plate and cannot change."""
        return self._config

    @config.setter
    def config(self, value: XenseConfig) -> None:
        old = self._config
        if old is not None and (value.rows, value.cols, value.pitch_mm) != (old.rows, old.cols, old.pitch_mm):
            raise ValueError(f"XensePads.config: the taxel layout {old.rows}×{old.cols} at {old.pitch_mm} mm is the "
                             f"model's plate; got {value.rows}×{value.cols} at {value.pitch_mm} mm")
        self._config = value
        self._ideal = not (value.noise_std_mm or value.gain_std or value.bias_std_mm or value.dead_taxel_fraction)
        gel = lambda cfg: (cfg.spread_mm, cfg.poisson_ratio, cfg.gel_thickness_mm)  # noqa: E731
        if old is None or gel(value) != gel(old):
            # The filter's gradients come out as the bulge displacement −ν h ∇dz [mm].
            self._filter = ElastomerFilter(value.rows, value.cols, value.spread_mm / value.pitch_mm,
                                           spacing=value.pitch_mm,
                                           gradient_gain=-value.poisson_ratio * value.gel_thickness_mm)

    @property
    def n_pads(self) -> int:
        return len(self.sides)

    def reset(self, rng: np.random.Generator) -> None:
        """Draw this episode's imperfections (gain, bias, dead taxels; pad after pad) and clear the latency
        buffer."""
        cfg = self.config
        self._rng = rng
        gains, biases, alive = [], [], []
        for _ in self.sides:
            gains.append(1.0 + cfg.gain_std * rng.standard_normal())
            biases.append(cfg.bias_std_mm * rng.standard_normal(3))
            alive.append(rng.random((cfg.rows, cfg.cols)) >= cfg.dead_taxel_fraction)
        self._gain = np.array(gains)[:, None, None, None]
        self._bias = np.stack(biases)[:, None, None, :]
        self._alive = np.stack(alive)[..., None]
        self._history: deque[XenseReading] = deque(maxlen=cfg.latency_frames + 1)

    # ---------------------------------------------------------------- reading
    def pad_wrenches(self, data: mujoco.MjData) -> np.ndarray:
        """Total force and moment (P, 6) [N, N·m] that touching objects exert on each pad, in the pad's frame,
        about its centre.

        From each pad's contact sensor (``reduce="netforce"``, geom1 = the pad): the net force ``F`` and torque
        ``T`` that the pad exerts on what it touches, in the world frame, at the force-weighted centroid ``p``
        of the contacts.  The pad feels ``−F`` and, about its centre ``c``, ``−(T + (p − c) × F)``; torsional
        friction is included.
        """
        sensed = data.sensordata[self._contact_index]  # (P, 10): found, force (3), torque (3), centroid (3)
        force = sensed[:, 1:4]
        lever = sensed[:, 7:10] - data.site_xpos[self.frame_sites]
        force_moment = np.empty((self.n_pads, 2, 3))
        np.negative(force, out=force_moment[:, 0])
        np.negative(sensed[:, 4:7] + _cross(lever, force), out=force_moment[:, 1])
        frame_mat = data.site_xmat[self.frame_sites].reshape(-1, 3, 3)
        return (force_moment @ frame_mat).reshape(-1, 6)  # row vectors times R: into each pad's frame

    def raw_depth_mm(self, data: mujoco.MjData) -> np.ndarray:
        """The raw penetration depth (P, rows, cols) [mm] (the tactile sensors' depth channel, from the last
        ``mj_step`` or ``mj_forward`` with sensors on), clipped at the gel thickness."""
        depth = data.sensordata[self._depth_index]  # (P, rows, cols) [m], a new array
        np.multiply(depth, 1e3, out=depth)
        return np.minimum(depth, self.config.gel_thickness_mm, out=depth)

    def measure(self, data: mujoco.MjData, observation_out: np.ndarray | None = None) -> XenseReading:
        """The ideal (noise-free, latency-free) reading (leading pad axis) of the current simulation state.

        A pad whose gel is not indented reads exactly zero, resultant included.  ``observation_out`` (float32,
        (pads·3, rows, cols)), if given, receives the deformation channel-first (:func:`deformation_observation`).
        """
        cfg = self.config
        depth = self.raw_depth_mm(data)  # (no early exit without contact: the tasks' pads always hold a tool)
        smooth, bulge_x, bulge_y = self._filter.with_gradient(depth)
        # Fields are built channel-first (P, 3, rows, cols), the layout of the observation, and returned as
        # channel-last views.
        deformation = np.empty((self.n_pads, 3, cfg.rows, cfg.cols))
        dz = np.maximum(smooth, 0.0, out=deformation[:, 2])  # ≤ thickness and ≥ 0 already, up to rounding
        total = dz.sum(axis=(1, 2))  # (P,); zero exactly where a pad's gel is not indented (dz ≡ 0 there)
        wrench = self.pad_wrenches(data)
        wrench = np.where((total > 0.0)[:, None], wrench, 0.0)  # an untouched pad reads zero, resultant too
        # Traction: each pad's contact force spread over its taxels in proportion to the local indentation:
        # traction = dz · (Fx, Fy, max(Fz, 0)) / Σdz, per pad (an untouched pad: 0 / tiny = 0).
        per_dz = wrench[:, :3] / np.maximum(total, _TINY)[:, None]
        np.maximum(per_dz[:, 2], 0.0, out=per_dz[:, 2])
        force = dz[:, None] * per_dz[:, :, None, None]
        # Shear: the tangential traction over the taxel's shear stiffness, clipped at the gel thickness; plus
        # the bulge −ν h ∇dz.
        shear = deformation[:, :2]
        np.multiply(force[:, :2], 1.0 / cfg.taxel_shear_stiffness, out=shear)
        np.clip(shear, -cfg.gel_thickness_mm, cfg.gel_thickness_mm, out=shear)
        shear[:, 0] += bulge_x
        shear[:, 1] += bulge_y
        reading = XenseReading(deformation.transpose(0, 2, 3, 1), force.transpose(0, 2, 3, 1), wrench)
        if observation_out is not None:
            deformation_observation(reading, out=observation_out)
        return reading

    def read(self, data: mujoco.MjData, observation_out: np.ndarray | None = None) -> XenseReading:
        """The reading the sensor reports now: :meth:`measure` with imperfections and latency applied.

        ``observation_out`` (float32, (pads·3, rows, cols)), if given, receives the reported deformation
        channel-first (:func:`deformation_observation`)."""
        if self._ideal and self._history.maxlen == 1:  # it reports what it measures now
            reading = self.measure(data, observation_out)
            self._history.append(reading)
            return reading
        self._history.append(self.measure(data))
        reading = self._history[0]
        if not self._ideal:
            reading = self._imperfect(reading)
        if observation_out is not None:
            deformation_observation(reading, out=observation_out)
        return reading

    def _imperfect(self, reading: XenseReading) -> XenseReading:
        """``reading`` with this episode's gain, bias, noise and dead taxels."""
        cfg = self.config
        deformation = self._gain * reading.deformation + self._bias
        if cfg.noise_std_mm:
            deformation = deformation + cfg.noise_std_mm * self._rng.standard_normal(deformation.shape)
        deformation = deformation * self._alive
        return XenseReading(deformation, reading.force * self._alive, reading.resultant)


_PAD_CONTACT_DIM = 10  # found, force (3), torque (3), centroid (3)
_TINY = np.finfo(float).tiny  # the smallest normal float: a divisor that is never zero


def _named_sensor(model: mujoco.MjModel, name: str):
    """The model's sensor ``name``; ValueError naming what to add where the model has none."""
    try:
        return model.sensor(name)
    except KeyError as err:
        raise ValueError(f"the model has no sensor {name!r}: add robot.pad_sensors_xml() to its <sensor> "
                         f"block") from err


def _pad_contact_sensor_address(model: mujoco.MjModel, side: str) -> int:
    """sensordata address of pad ``side``'s net-wrench contact sensor (see robot.pad_sensors_xml)."""
    name = f"{side}_pad_contact"
    sensor = _named_sensor(model, name)
    pad = model.geom(f"{side}_pad").id
    if (sensor.type[0] != mujoco.mjtSensor.mjSENS_CONTACT or int(sensor.dim[0]) != _PAD_CONTACT_DIM
            or sensor.objid[0] != pad):
        raise ValueError(f"sensor {name!r} must be a contact sensor on geom {side}_pad with "
                         f'num="1" reduce="netforce" data="found force torque pos"')
    return int(sensor.adr[0])


def _tactile_sensor_address(model: mujoco.MjModel, side: str, plate: int) -> int:
    """sensordata address of pad ``side``'s tactile sensor ``{side}_tactile`` on its taxel plate, whose first
    ``mesh_vertnum`` values are the depths [m] at the plate mesh's vertices (see robot.pad_sensors_xml)."""
    name = f"{side}_tactile"
    sensor = _named_sensor(model, name)
    mesh = model.geom_dataid[plate]
    if (sensor.type[0] != mujoco.mjtSensor.mjSENS_TACTILE or sensor.refid[0] != plate or sensor.objid[0] != mesh
            or sensor.cutoff[0] != 0 or sensor.noise[0] != 0):
        raise ValueError(f"sensor {name!r} must be a tactile sensor on geom {side}_pad_surface and its mesh, "
                         f"without cutoff or noise (the Xense model adds its own imperfections)")
    return int(sensor.adr[0])


class XenseSensor:
    """The sim Xense sensor of one pad: :class:`XensePads` of that one side, with readings without the pad
    axis.

    Args:
        model: compiled model with geoms ``{side}_pad`` (collision) and ``{side}_pad_surface`` (taxel plate),
            site ``{side}_pad_frame`` and a contact sensor ``{side}_pad_contact``.
        side: ``"left"`` or ``"right"``.
        config: sensor parameters.
    """

    def __init__(self, model: mujoco.MjModel, side: str, config: XenseConfig | None = None) -> None:
        self.side = side
        self._pads = XensePads(model, (side,), config)
        self.pad_geom = int(self._pads.pad_geoms[0])
        self.frame_site = int(self._pads.frame_sites[0])
        self.taxel_xy_mm = self._pads.taxel_xy_mm[0]

    @property
    def config(self) -> XenseConfig:
        return self._pads.config

    @config.setter
    def config(self, value: XenseConfig) -> None:
        self._pads.config = value

    def reset(self, rng: np.random.Generator) -> None:
        """Draw this episode's imperfections (gain, bias, dead taxels) and clear the latency buffer."""
        self._pads.reset(rng)

    def pad_wrench(self, data: mujoco.MjData) -> np.ndarray:
        """Total force and moment (6,) [N, N·m] that touching objects exert on the pad, pad frame, about its centre."""
        return self._pads.pad_wrenches(data)[0]

    def raw_depth_mm(self, data: mujoco.MjData) -> np.ndarray:
        """The raw penetration depth (rows, cols) [mm], clipped at the gel thickness."""
        return self._pads.raw_depth_mm(data)[0]

    def measure(self, data: mujoco.MjData) -> XenseReading:
        """The ideal (noise-free, latency-free) reading of the current simulation state."""
        return self._pads.measure(data).pad(0)

    def read(self, data: mujoco.MjData) -> XenseReading:
        """The reading the sensor reports now: :meth:`measure` with imperfections and latency applied."""
        return self._pads.read(data).pad(0)


def _taxel_plate(model: mujoco.MjModel, side: str, n_taxel: int, cfg: XenseConfig) -> int:
    """Id of pad ``side``'s taxel plate geom ``{side}_pad_surface``: a mesh with one vertex per taxel."""
    name = f"{side}_pad_surface"
    try:
        geom = model.geom(name).id
    except KeyError as err:
        raise ValueError(f"the model has no taxel plate geom {name!r}") from err
    if model.geom_type[geom] != mujoco.mjtGeom.mjGEOM_MESH:
        raise ValueError(f"taxel plate geom {name!r} must be a mesh geom (its vertices are the taxels)")
    count = int(model.mesh_vertnum[model.geom_dataid[geom]])
    if count != n_taxel:
        raise ValueError(f"taxel plate {name!r} has {count} vertices, config expects {cfg.rows}×{cfg.cols}")
    return geom


def _taxel_order(model: mujoco.MjModel, gid: int, frame_site: int,
                 cfg: XenseConfig) -> tuple[np.ndarray, np.ndarray]:
    """Permutation (rows·cols,): the plate mesh's vertex at each row-major (row along x, col along y) pad-frame
    taxel, and the taxel centres (rows, cols, 2) [mm] in the pad frame."""
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    surface_geom = model.geom(gid).name
    mesh = model.geom_dataid[gid]
    start, count = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
    verts = model.mesh_vert[start : start + count]
    world = data.geom_xpos[gid] + verts @ data.geom_xmat[gid].reshape(3, 3).T
    site_pos = data.site_xpos[frame_site]
    site_mat = data.site_xmat[frame_site].reshape(3, 3)
    local = (world - site_pos) @ site_mat
    pitch = cfg.pitch_mm * 1e-3
    row = np.rint(local[:, 0] / pitch + (cfg.rows - 1) / 2).astype(int)
    col = np.rint(local[:, 1] / pitch + (cfg.cols - 1) / 2).astype(int)
    flat = row * cfg.cols + col
    if sorted(flat.tolist()) != list(range(cfg.rows * cfg.cols)) or np.abs(local[:, 2]).max() > 1e-4:
        raise ValueError(f"taxel plate of {surface_geom} does not match a {cfg.rows}×{cfg.cols} grid "
                         f"at {cfg.pitch_mm} mm pitch on the pad surface")
    order = np.empty_like(flat)
    order[flat] = np.arange(len(flat))
    taxel_xy_mm = np.stack([local[order, 0], local[order, 1]], -1).reshape(cfg.rows, cfg.cols, 2) * 1e3
    return order, taxel_xy_mm


def deformation_observation(reading: XenseReading, out: np.ndarray | None = None) -> np.ndarray:
    """A multi-pad reading's deformation (pads, rows, cols, 3) [mm] as the environment's float32 ``tactile``
    layout (pads·3, rows, cols): ``[pad0 dx, pad0 dy, pad0 dz, pad1 dx, ...]``; into ``out`` if given."""
    fields = reading.deformation.transpose(0, 3, 1, 2)  # (pads, 3, rows, cols)
    if out is None:
        return fields.reshape((-1,) + fields.shape[2:]).astype(np.float32)
    np.copyto(out.reshape(fields.shape), fields, casting="same_kind")
    return out


def in_contact(tactile: np.ndarray, threshold_mm: float = XenseConfig.contact_threshold_mm,
               min_taxels: int = 3) -> bool:
    """Whether a (6, rows, cols) tactile observation shows contact on either pad.

    Contact = at least ``min_taxels`` taxels of one pad with ``dz`` above ``threshold_mm``.  The same rule
    labels contact phases for AVTAG.
    """
    touching = tactile[2::3] > threshold_mm  # dz of each pad (P, rows, cols)
    return int(touching.sum(axis=(1, 2)).max()) >= min_taxels

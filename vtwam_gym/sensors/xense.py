"""The simulated Xense sensor: a 35×20 grid of 3-D gel-surface deformation vectors, a force field and a
6-D resultant per finger pad, computed once per control step.

Model, per pad (pad frame: x along the finger, y across it, z into the gel; see :mod:`vtwam_gym.robot`):

1. **Normal indentation** ``d ≥ 0`` at each taxel: MuJoCo's native ``tactile`` sensor on a ``builtin="plate"``
   mesh with one vertex per taxel reports the raw penetration depth of the other geom at that taxel.
   Clipped at the gel thickness.
2. **Elastomer coupling**: the gel spreads a point load into a smooth bump and is clamped at its frame.
   ``dz = (I − ℓ²∇²)⁻¹ d`` with zero (clamped) border — a screened-Poisson smoothing with spread length ℓ,
   solved exactly in the sine basis of the Dirichlet Laplacian (four small matrix products).  The
   incompressible gel bulges outward around an indentation: a lateral displacement ``−ν h ∇dz``.
3. **Signed shear**: the tangential force that the touching object exerts on the pad (from
   ``mjData.efc_force`` of the pad's contacts, rotated into the pad frame) is spread over the taxels in
   proportion to the local pressure ``dz`` and divided by the per-taxel shear stiffness ``G·A/h``.  MuJoCo's
   friction cone gives stick (shear holds under a static tangential load) and slip (shear capped at μ·Fn).
   MuJoCo's own tactile speed channels are unsigned slip speeds, not displacements, and are not used.
4. **Imperfections** (all off by default, seeded per episode): white noise, per-episode gain and bias,
   dead taxels, and a latency of whole frames.

Outputs (:class:`XenseReading`): ``deformation`` (35, 20, 3) mm as ``[dx, dy, dz]``; ``force`` (35, 20, 3) N,
the per-taxel traction force; ``resultant`` (6,) ``[Fx, Fy, Fz, Mx, My, Mz]`` in N and N·m about the pad
centre, in the pad frame.  Sign convention: the force is the one the object exerts *on* the pad, so pressing
gives ``Fz > 0, dz > 0`` and an object dragged toward +x gives ``Fx > 0, dx > 0``.

Cost: the native sensor runs inside ``mj_step``; the environment disables sensors (``mjDSBL_SENSOR``) for
all but the last physics substep of a control step, so the depth, the contact forces and the field are
computed once per control step and describe the same instant.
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
    """One frame of one pad: ``deformation`` (rows, cols, 3) mm, ``force`` (rows, cols, 3) N,
    ``resultant`` (6,) [N, N·m], all in the pad frame."""

    deformation: np.ndarray
    force: np.ndarray
    resultant: np.ndarray

    @classmethod
    def zeros(cls, rows: int, cols: int) -> XenseReading:
        return cls(np.zeros((rows, cols, 3)), np.zeros((rows, cols, 3)), np.zeros(6))


class ElastomerFilter:
    """Exact solver of ``(I − ℓ²∇²) u = d`` on a (rows, cols) grid with zero Dirichlet border.

    The 5-point Dirichlet Laplacian is diagonal in the discrete sine basis, so the solve is
    ``U_r (F ∘ (U_rᵀ d U_c)) U_cᵀ`` with a precomputed filter F.
    """

    def __init__(self, rows: int, cols: int, spread_taxels: float) -> None:
        self.basis_r, eig_r = _dirichlet_sine_basis(rows)
        self.basis_c, eig_c = _dirichlet_sine_basis(cols)
        self.filter = 1.0 / (1.0 + spread_taxels**2 * (eig_r[:, None] + eig_c[None, :]))

    def __call__(self, field: np.ndarray) -> np.ndarray:
        """Smooth ``field`` (rows, cols) or (rows, cols, k); returns the same shape."""
        if field.ndim == 3:
            return np.stack([self(field[..., k]) for k in range(field.shape[-1])], axis=-1)
        spectrum = self.basis_r.T @ field @ self.basis_c
        return self.basis_r @ (self.filter * spectrum) @ self.basis_c.T


def _central_gradient(field: np.ndarray, spacing: float) -> np.ndarray:
    """Gradient (rows, cols, 2) of ``field`` (rows, cols) by central differences, zero beyond the border
    (the gel is clamped there)."""
    grad = np.zeros(field.shape + (2,))
    grad[:-1, :, 0] += field[1:]
    grad[1:, :, 0] -= field[:-1]
    grad[:, :-1, 1] += field[:, 1:]
    grad[:, 1:, 1] -= field[:, :-1]
    grad /= 2.0 * spacing
    return grad


def _dirichlet_sine_basis(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal eigenvectors (n, n) and eigenvalues (n,) of the 1-D Dirichlet Laplacian −∂² (unit grid)."""
    k = np.arange(1, n + 1)
    idx = np.arange(1, n + 1)
    basis = np.sqrt(2.0 / (n + 1)) * np.sin(np.pi * np.outer(idx, k) / (n + 1))
    eig = 2.0 - 2.0 * np.cos(np.pi * k / (n + 1))
    return basis, eig


class XenseSensor:
    """The sim Xense sensor of one pad.

    Args:
        model: compiled model with geoms ``{side}_pad`` (collision) and ``{side}_pad_surface`` (taxel plate),
            site ``{side}_pad_frame`` and a tactile sensor ``{side}_tactile``.
        side: ``"left"`` or ``"right"``.
        config: sensor parameters.
    """

    def __init__(self, model: mujoco.MjModel, side: str, config: XenseConfig | None = None) -> None:
        self.model = model
        self.side = side
        self.config = config or XenseConfig()
        cfg = self.config
        self.pad_geom = model.geom(f"{side}_pad").id
        self.pad_body = model.geom_bodyid[self.pad_geom]
        self.frame_site = model.site(f"{side}_pad_frame").id
        sensor = model.sensor(f"{side}_tactile")
        self._adr = int(sensor.adr[0])
        self._ntaxel = cfg.rows * cfg.cols
        if int(sensor.dim[0]) != 3 * self._ntaxel:
            raise ValueError(
                f"tactile sensor {side}_tactile has {sensor.dim[0] // 3} taxels, config expects "
                f"{cfg.rows}×{cfg.cols}"
            )
        self._order = self._taxel_order(model, f"{side}_pad_surface")
        self._filter = ElastomerFilter(cfg.rows, cfg.cols, cfg.spread_mm / cfg.pitch_mm)
        self._elliptic = model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
        self._force6 = np.zeros(6)
        self.reset(np.random.default_rng(0))

    # ------------------------------------------------------------------ setup
    def _taxel_order(self, model: mujoco.MjModel, surface_geom: str) -> np.ndarray:
        """Permutation from the mesh's vertex order to row-major (row along x, col along y) pad-frame order."""
        cfg = self.config
        data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, data)
        gid = model.geom(surface_geom).id
        mesh = model.geom_dataid[gid]
        start, count = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
        verts = model.mesh_vert[start : start + count]
        world = data.geom_xpos[gid] + verts @ data.geom_xmat[gid].reshape(3, 3).T
        site_pos = data.site_xpos[self.frame_site]
        site_mat = data.site_xmat[self.frame_site].reshape(3, 3)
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
        self.taxel_xy_mm = np.stack([local[order, 0], local[order, 1]], -1).reshape(cfg.rows, cfg.cols, 2) * 1e3
        return order

    def reset(self, rng: np.random.Generator) -> None:
        """Draw this episode's imperfections (gain, bias, dead taxels) and clear the latency buffer."""
        cfg = self.config
        self._rng = rng
        self._gain = 1.0 + cfg.gain_std * rng.standard_normal()
        self._bias = cfg.bias_std_mm * rng.standard_normal(3)
        self._alive = (rng.random((cfg.rows, cfg.cols)) >= cfg.dead_taxel_fraction)[..., None]
        self._history: deque[XenseReading] = deque(maxlen=cfg.latency_frames + 1)

    # ---------------------------------------------------------------- reading
    def pad_wrench(self, data: mujoco.MjData) -> np.ndarray:
        """Total force and moment (6,) [N, N·m] that touching objects exert on the pad, pad frame, about its centre."""
        if data.ncon == 0:
            return np.zeros(6)
        contacts = data.contact
        geom = contacts.geom
        on_pad = np.flatnonzero((geom[:, 0] == self.pad_geom) | (geom[:, 1] == self.pad_geom))
        on_pad = on_pad[contacts.efc_address[on_pad] >= 0]  # skip excluded / inactive contacts
        if on_pad.size == 0:
            return np.zeros(6)
        local = self._contact_frame_forces(data, on_pad)
        frames = contacts.frame[on_pad].reshape(-1, 3, 3)  # rows: normal, tangent1, tangent2 (world)
        world = np.einsum("nij,ni->nj", frames, local)
        # The contact normal points from geom1 to geom2 and the force acts on geom2 along +normal.
        world *= np.where(geom[on_pad, 0] == self.pad_geom, -1.0, 1.0)[:, None]
        frame_pos = data.site_xpos[self.frame_site]
        frame_mat = data.site_xmat[self.frame_site].reshape(3, 3)
        force = world.sum(axis=0)
        lever = contacts.pos[on_pad] - frame_pos
        # r × F written out: np.cross costs more than the whole rest of this function on a few contacts.
        moment = np.array([
            (lever[:, 1] * world[:, 2] - lever[:, 2] * world[:, 1]).sum(),
            (lever[:, 2] * world[:, 0] - lever[:, 0] * world[:, 2]).sum(),
            (lever[:, 0] * world[:, 1] - lever[:, 1] * world[:, 0]).sum(),
        ])
        return np.concatenate([frame_mat.T @ force, frame_mat.T @ moment])

    def _contact_frame_forces(self, data: mujoco.MjData, contact_ids: np.ndarray) -> np.ndarray:
        """Normal and two tangential forces (n, 3) [N] of the given contacts, in their contact frames."""
        out = np.zeros((len(contact_ids), 3))
        if self._elliptic:
            # With elliptic cones efc_force holds the contact-frame forces directly: normal first.
            adr = data.contact.efc_address[contact_ids]
            dim = data.contact.dim[contact_ids]
            out[:, 0] = data.efc_force[adr]
            has_friction = dim >= 3
            out[has_friction, 1] = data.efc_force[adr[has_friction] + 1]
            out[has_friction, 2] = data.efc_force[adr[has_friction] + 2]
            return out
        for row, c in enumerate(contact_ids):
            mujoco.mj_contactForce(self.model, data, int(c), self._force6)
            out[row] = self._force6[:3]
        return out

    def raw_depth_mm(self, data: mujoco.MjData) -> np.ndarray:
        """MuJoCo's raw penetration depth (rows, cols) [mm], clipped at the gel thickness."""
        cfg = self.config
        depth = data.sensordata[self._adr : self._adr + self._ntaxel][self._order]
        return np.minimum(depth.reshape(cfg.rows, cfg.cols) * 1e3, cfg.gel_thickness_mm)

    def measure(self, data: mujoco.MjData) -> XenseReading:
        """The ideal (noise-free, latency-free) reading of the current simulation state."""
        cfg = self.config
        depth = self.raw_depth_mm(data)
        wrench = self.pad_wrench(data)
        if not depth.any():
            return XenseReading.zeros(cfg.rows, cfg.cols)
        dz = np.clip(self._filter(depth), 0.0, cfg.gel_thickness_mm)
        bulge = -cfg.poisson_ratio * cfg.gel_thickness_mm * _central_gradient(dz, cfg.pitch_mm)
        weights = dz / dz.sum()
        normal_force = max(wrench[2], 0.0)
        force = np.concatenate(
            [weights[..., None] * wrench[None, None, :2], (weights * normal_force)[..., None]], axis=-1
        )
        shear = np.clip(force[..., :2] / cfg.taxel_shear_stiffness, -cfg.gel_thickness_mm, cfg.gel_thickness_mm)
        deformation = np.concatenate([shear + bulge, dz[..., None]], axis=-1)
        return XenseReading(deformation, force, wrench)

    def read(self, data: mujoco.MjData) -> XenseReading:
        """The reading the sensor reports now: :meth:`measure` with imperfections and latency applied."""
        cfg = self.config
        ideal = self.measure(data)
        self._history.append(ideal)
        reading = self._history[0]
        if not (cfg.noise_std_mm or cfg.gain_std or cfg.bias_std_mm or cfg.dead_taxel_fraction):
            return reading
        deformation = self._gain * reading.deformation + self._bias
        if cfg.noise_std_mm:
            deformation = deformation + cfg.noise_std_mm * self._rng.standard_normal(deformation.shape)
        deformation = deformation * self._alive
        return XenseReading(deformation, reading.force * self._alive, reading.resultant)


def in_contact(tactile: np.ndarray, threshold_mm: float = XenseConfig.contact_threshold_mm,
               min_taxels: int = 3) -> bool:
    """Whether a (6, rows, cols) tactile observation shows contact on either pad.

    Contact = at least ``min_taxels`` taxels of one pad with ``dz`` above ``threshold_mm``.  The same rule
    labels contact phases for AVTAG.
    """
    dz = tactile[[2, 5]]
    return bool(((dz > threshold_mm).sum(axis=(1, 2)) >= min_taxels).any())

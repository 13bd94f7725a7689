"""Seeded contact-disturbance randomisation, shared by every task.

A task declares which disturbances make sense for it with a :class:`DisturbanceSet` (its ``disturbances``
attribute).  At every reset with ``disturbance=True`` the environment draws one :class:`DisturbancePlan`
from its ``np_random`` — so the same seed gives the same disturbances — and applies it:

* ``shift``: a named mocap body (a support plane, a fixture, a board) moves by a drawn offset [m] at a
  drawn control step, spread over ``duration_steps`` steps (the paper's vase experiment: the support plane
  moves down 10–30 mm at a random moment).
* ``push``: a lateral force [N] on a named body (the tool or the object) for a few steps.
* ``friction_scale``: multiplies the friction of the task's contact geoms for the whole episode.
* ``softness_scale``: multiplies the contact time constant (solref[0]) of those geoms (softer contact).
* ``sensor_noise_mm``: white noise on the tactile field (the per-episode gain/bias jitter it also sets is not
  applied: see ``VTWAMEnv.reset``).

Everything that was applied is reported in ``info["disturbance"]`` (a plain dict of floats, ints and
strings) so that rollouts can be filtered and analysed.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np


@dataclass(frozen=True)
class ShiftSpec:
    """A mocap body that may move mid-episode.

    Attributes:
        body: name of the mocap body.
        direction: unit direction (3,) in the world frame (e.g. ``(0, 0, -1)`` for "down").
        magnitude: (low, high) distance range [m].
        window: (low, high) range of the start step.
        duration_steps: control steps over which the move is spread.
        lateral: (low, high) range [m] of an extra random horizontal offset (x, y each), 0 for none.
    """

    body: str
    direction: tuple[float, float, float]
    magnitude: tuple[float, float]
    window: tuple[int, int]
    duration_steps: int = 8
    lateral: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class PushSpec:
    """A lateral force on a body for a few control steps: magnitude (low, high) [N] in a random horizontal
    direction, starting in ``window`` (steps)."""

    body: str
    magnitude: tuple[float, float]
    window: tuple[int, int]
    duration_steps: int = 5


@dataclass(frozen=True)
class DisturbanceSet:
    """The standard disturbances of one task; each entry is drawn independently with its probability.

    Attributes:
        shift, push: optional mechanical disturbances and the probability that each happens.
        contact_geoms: geoms whose friction / softness are randomised.
        friction_scale: (low, high) multiplier range, applied with probability ``p_friction``.
        softness_scale: (low, high) solref time-constant multiplier range, probability ``p_softness``.
        sensor_noise_mm: (low, high) tactile white-noise range [mm], probability ``p_sensor``.
    """

    shift: ShiftSpec | None = None
    p_shift: float = 1.0
    push: PushSpec | None = None
    p_push: float = 0.0
    contact_geoms: tuple[str, ...] = ()
    friction_scale: tuple[float, float] = (0.7, 1.3)
    p_friction: float = 0.5
    softness_scale: tuple[float, float] = (1.0, 2.0)
    p_softness: float = 0.3
    sensor_noise_mm: tuple[float, float] = (0.005, 0.02)
    p_sensor: float = 0.5


@dataclass
class DisturbancePlan:
    """What one episode gets: every field is None/1.0/0 when that disturbance is off."""

    shift_body: str | None = None
    shift_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    shift_step: int = -1
    shift_duration: int = 1
    push_body: str | None = None
    push_force: tuple[float, float, float] = (0.0, 0.0, 0.0)
    push_step: int = -1
    push_duration: int = 1
    friction_scale: float = 1.0
    softness_scale: float = 1.0
    sensor_noise_mm: float = 0.0
    applied: dict = field(default_factory=dict)
    _info_cache: dict | None = field(default=None, repr=False, compare=False)

    @property
    def any(self) -> bool:
        return (
            self.shift_body is not None
            or self.push_body is not None
            or self.friction_scale != 1.0
            or self.softness_scale != 1.0
            or self.sensor_noise_mm > 0.0
        )

    def shift_fraction(self, step: int) -> float:
        """Fraction in [0, 1] of the shift applied after control step ``step``."""
        if self.shift_body is None or step < self.shift_step:
            return 0.0
        return min(1.0, (step - self.shift_step + 1) / self.shift_duration)

    def push_active(self, step: int) -> bool:
        return self.push_body is not None and self.push_step <= step < self.push_step + self.push_duration

    def as_info(self) -> dict:
        """The plan as a JSON-friendly dict, plus the events applied so far."""
        if self._info_cache is None:
            info = {k: v for k, v in asdict(self).items() if k not in ("applied", "_info_cache")}
            info["shift_offset"] = [float(x) for x in self.shift_offset]
            info["push_force"] = [float(x) for x in self.push_force]
            info["active"] = self.any
            self._info_cache = info
        return {**self._info_cache, **self.applied}


def draw_plan(spec: DisturbanceSet, rng: np.random.Generator) -> DisturbancePlan:
    """Draw one episode's disturbances from ``spec``; the draw order is fixed so seeds reproduce."""
    plan = DisturbancePlan()
    draws = rng.random(5)  # one uniform per disturbance kind, drawn whether or not it is used
    if spec.shift is not None and draws[0] < spec.p_shift:
        s = spec.shift
        mag = rng.uniform(*s.magnitude)
        offset = mag * np.asarray(s.direction, float)
        if s.lateral[1] > 0:
            offset[:2] += rng.uniform(s.lateral[0], s.lateral[1], 2) * rng.choice([-1.0, 1.0], 2)
        plan.shift_body = s.body
        plan.shift_offset = tuple(float(x) for x in offset)
        plan.shift_step = int(rng.integers(s.window[0], s.window[1] + 1))
        plan.shift_duration = max(1, s.duration_steps)
    if spec.push is not None and draws[1] < spec.p_push:
        p = spec.push
        angle = rng.uniform(0, 2 * np.pi)
        mag = rng.uniform(*p.magnitude)
        plan.push_body = p.body
        plan.push_force = (float(mag * np.cos(angle)), float(mag * np.sin(angle)), 0.0)
        plan.push_step = int(rng.integers(p.window[0], p.window[1] + 1))
        plan.push_duration = p.duration_steps
    if spec.contact_geoms and draws[2] < spec.p_friction:
        plan.friction_scale = float(rng.uniform(*spec.friction_scale))
    if spec.contact_geoms and draws[3] < spec.p_softness:
        plan.softness_scale = float(rng.uniform(*spec.softness_scale))
    if draws[4] < spec.p_sensor:
        plan.sensor_noise_mm = float(rng.uniform(*spec.sensor_noise_mm))
    return plan

"""The frozen VT-WAM as a torchrl actor, and the residual policy / critic that fine-tune it.

* :class:`VTWAMActor` — a ``TensorDictModule`` around a loaded, frozen VT-WAM in visual-cache mode. It
  keeps the receding-horizon chunk queue of :class:`~vtwam_policy.rollout.ChunkExecutor` (the one place
  chunk execution lives): a 16-action chunk is predicted, its first ``execute_steps`` (default 8, i.e. a
  replan every 0.27 s at 30 Hz) are played, then it replans from the newest observation. The queue is
  emptied at every episode start, signalled by ``is_init`` (torchrl's ``InitTracker`` transform) or by
  :meth:`VTWAMActor.reset`. Usable on its own as an evaluation policy (``env.rollout(steps, actor)``).

* The residual policy sees three inputs (:data:`RESIDUAL_OBS_KEYS`), all produced by
  :class:`vtwam_gym.wrappers.ResidualActionWrapper`:

  - ``proprio`` (17,): TCP position [m], 6-D rotation, gripper opening [m], joint positions [rad];
  - ``tactile_features`` (14,): per pad normal load, signed shear (x, y), contact area, centre of pressure
    (x, y) and peak indentation (:func:`vtwam_gym.wrappers.tactile_features`, the one place they are computed);
  - ``base_action`` (7,): what the frozen VT-WAM does now;
  - and, where the observation has it, ``visual_target`` (2,) [mm]: where the insertion seats, read from the
    base's visual tokens (:mod:`vtwam_policy.visual_target`, ``ResidualConfig.visual_target``).
    :func:`residual_input_keys` says which keys an observation gives.

  It is a Gaussian squashed by tanh into [-1, 1] (``TanhNormal``) whose mean comes from an MLP with a
  zero-initialised last layer and whose spread is a state-independent learnt log-std; the wrapper applies
  ``clip(base + scale · residual, -1, 1)``. At initial weights the deterministic residual is exactly 0, so
  training starts at the base policy.

* The critic additionally sees ``privileged`` (:func:`critic_input_keys`): the simulator's privileged state
  (tool and TCP pose, tool-object contact force [N], the task's hidden geometry and progress, and the
  episode's elapsed fraction). Only the critic reads it, and only during training; the deployed policy is
  base + residual actor.

Both MLPs squash their concatenated input with ``symlog(x) = sign(x) · log(1 + |x|)`` so inputs of very
different magnitudes (rad, m, N) enter at comparable scale without running statistics.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator

from vtwam_policy.model import VTWAM
from vtwam_policy.rollout import DEFAULT_EXECUTE_STEPS, ChunkExecutor

RESIDUAL_OBS_KEYS: tuple[str, ...] = ("proprio", "tactile_features", "base_action")
#: inputs the residual reads when its environment provides them
OPTIONAL_RESIDUAL_OBS_KEYS: tuple[str, ...] = ("visual_target",)
ACTION_DIM = 7
DEFAULT_HIDDEN = (256, 256)
INITIAL_RESIDUAL_STD = 0.5  # pre-tanh std: residual exploration of ~0.05 action units at scale 0.1


class VTWAMActor(TensorDictModuleBase):
    """A frozen VT-WAM policy as a torchrl module: reads an observation TensorDict, writes ``out_key``.

    Args:
        model: a trained :class:`VTWAM`; it is put in eval mode and its parameters frozen.
        mode: inference mode (``visual_cache``, the default, or ``joint``).
        execute_steps: actions played from each chunk before replanning (1..16, default 8).
        instruction: the task instruction (default: the model config's).
        out_key: where the action (7,) float32 in [-1, 1] is written (default ``action``).

    The input TensorDict has batch size ``[]`` or ``[1]`` (one environment: the chunk queue belongs to it)
    and holds ``wrist_rgb`` (128, 128, 3) uint8, ``tactile`` (6, 35, 20) mm (tactile variants), ``proprio``
    (17,); an ``is_init`` entry that is True resets the queue (reseeding its noise from an internal counter
    that :meth:`reset` sets). :attr:`executor` is the underlying ``ChunkExecutor``, a plain
    ``obs -> action`` callable with ``reset(seed)`` for gymnasium wrappers.
    """

    def __init__(
        self,
        model: VTWAM,
        mode: str = "visual_cache",
        execute_steps: int = DEFAULT_EXECUTE_STEPS,
        instruction: str | None = None,
        out_key: str = "action",
    ) -> None:
        super().__init__()
        model.requires_grad_(False)
        self.executor = ChunkExecutor(model, mode=mode, execute_steps=execute_steps, instruction=instruction)
        self.model = self.executor.model
        self.in_keys = ["wrist_rgb", "proprio"] + (["tactile"] if model.config.has_tactile else [])
        self.out_keys = [out_key]
        self._next_seed = 0

    @property
    def execute_steps(self) -> int:
        """Environment steps between replans."""
        return self.executor.execute_steps

    def reset(self, seed: int = 0) -> None:
        """Empty the chunk queue and seed the sampling noise (call at every episode start)."""
        self.executor.reset(seed)
        self._next_seed = int(seed) + 1

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims > 1 or tensordict.numel() != 1:
            raise ValueError(
                f"VTWAMActor runs one environment (batch size [] or [1]), got {list(tensordict.batch_size)}; "
                "use one actor per environment (e.g. one per collector worker)"
            )
        missing = [key for key in self.in_keys if key not in tensordict.keys()]
        if missing:
            raise ValueError(f"VTWAMActor input lacks {missing}")
        if "is_init" in tensordict.keys() and bool(tensordict.get("is_init").any()):
            self.reset(self._next_seed)
        observation = {key: tensordict.get(key).reshape(-1, *tensordict.get(key).shape[tensordict.batch_dims :])[0]
                       for key in self.in_keys}
        action = self.executor({key: value.cpu().numpy() for key, value in observation.items()})
        action = torch.as_tensor(action, device=tensordict.device).reshape(*tensordict.batch_size, ACTION_DIM)
        tensordict.set(self.out_keys[0], action)
        return tensordict


def symlog(x: torch.Tensor) -> torch.Tensor:
    """``sign(x) · log(1 + |x|)``: identity near 0, logarithmic for large magnitudes."""
    return torch.sign(x) * torch.log1p(torch.abs(x))


class ConcatMLP(nn.Module):
    """MLP over the concatenation of several (…, d_i) inputs (symlog-squashed), tanh hidden layers.

    ``zero_last``: the output layer starts at exactly zero (weights and bias).
    """

    def __init__(self, in_dim: int, out_dim: int, hidden: Sequence[int] = DEFAULT_HIDDEN, zero_last: bool = False):
        super().__init__()
        layers: list[nn.Module] = []
        width = in_dim
        for size in hidden:
            layers += [nn.Linear(width, size), nn.Tanh()]
            width = size
        self.body = nn.Sequential(*layers)
        self.head = nn.Linear(width, out_dim)
        for layer in self.body:
            if isinstance(layer, nn.Linear):
                nn.init.orthogonal_(layer.weight, math.sqrt(2))
                nn.init.zeros_(layer.bias)
        if zero_last:
            nn.init.zeros_(self.head.weight)
            nn.init.zeros_(self.head.bias)
        else:
            nn.init.orthogonal_(self.head.weight, 1.0)
            nn.init.zeros_(self.head.bias)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.head(self.body(symlog(torch.cat(inputs, dim=-1))))


class SeatServo(nn.Module):
    """A fixed prior of the residual's mean: steer x and y toward the visual target (where the insertion seats).

    ``visual_target`` (…, 2) [mm] -> pre-tanh mean (…, 7): ``limit · tanh(gain · visual_target / (step_mm ·
    limit))`` on x and y, 0 on every other axis, where ``step_mm`` is the largest correction the residual makes a
    step (5 mm × its scale). While the offset is small that is ``gain`` of it a step; far off the correction
    saturates at ``tanh(limit)`` of the step (0.905 for the default 1.5). The pre-tanh bound matters: a mean deep
    in tanh saturation (``gain · 40 mm / 1.25 mm`` = 16 unbounded) makes the TanhNormal's log-probabilities, and
    with them PPO's ratios, meaningless (measured: approximate KL in the hundreds, entropy estimate −36).
    No parameters: the learnt mean adds to it.
    """

    def __init__(self, gain: float, step_mm: float, input_index: int, limit: float = 1.5):
        super().__init__()
        if not (gain > 0 and step_mm > 0 and limit > 0):
            raise ValueError(f"SeatServo needs a positive gain, step and limit, got {gain!r}, {step_mm!r}, {limit!r}")
        self.gain, self.step_mm, self.limit = float(gain), float(step_mm), float(limit)
        self.input_index = int(input_index)

    def forward(self, inputs: Sequence[torch.Tensor]) -> torch.Tensor:
        target = inputs[self.input_index]
        steer = self.limit * torch.tanh(self.gain * target / (self.step_mm * self.limit))
        return torch.cat([steer, torch.zeros(*target.shape[:-1], ACTION_DIM - 2, dtype=target.dtype,
                                             device=target.device)], dim=-1)


class ResidualGaussian(nn.Module):
    """Residual policy head: inputs -> (loc, scale) of a (7,) pre-tanh Gaussian.

    ``loc`` comes from a :class:`ConcatMLP` with a zero-initialised last layer, plus ``prior(inputs)`` where one
    is given (a fixed :class:`SeatServo`); ``scale`` from a learnt, state-independent log-std starting at
    ``log(initial_std)``.
    """

    def __init__(self, in_dim: int, hidden: Sequence[int] = DEFAULT_HIDDEN, initial_std: float = INITIAL_RESIDUAL_STD,
                 prior: nn.Module | None = None):
        super().__init__()
        if not initial_std > 0:
            raise ValueError(f"initial_std must be positive, got {initial_std!r}")
        self.mean = ConcatMLP(in_dim, ACTION_DIM, hidden, zero_last=True)
        self.log_std = nn.Parameter(torch.full((ACTION_DIM,), math.log(initial_std)))
        self.prior = prior

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc = self.mean(*inputs)
        if self.prior is not None:
            loc = loc + self.prior(inputs)
        return loc, self.log_std.exp().expand_as(loc)


def residual_input_keys(obs_dims: Mapping[str, int]) -> tuple[str, ...]:
    """The residual policy's inputs for observations of these keys: :data:`RESIDUAL_OBS_KEYS`, then those of
    :data:`OPTIONAL_RESIDUAL_OBS_KEYS` that ``obs_dims`` has."""
    return RESIDUAL_OBS_KEYS + tuple(key for key in OPTIONAL_RESIDUAL_OBS_KEYS if key in obs_dims)


def critic_input_keys(obs_dims: Mapping[str, int]) -> tuple[str, ...]:
    """The critic's inputs: the residual's (:func:`residual_input_keys`) and ``privileged``."""
    return residual_input_keys(obs_dims) + ("privileged",)


def _input_dim(obs_dims: Mapping[str, int], keys: Sequence[str]) -> int:
    missing = [key for key in keys if key not in obs_dims]
    if missing:
        raise ValueError(f"observation dims lack {missing} (have {sorted(obs_dims)})")
    return sum(int(obs_dims[key]) for key in keys)


def make_residual_actor(
    obs_dims: Mapping[str, int],
    hidden: Sequence[int] = DEFAULT_HIDDEN,
    initial_std: float = INITIAL_RESIDUAL_STD,
    action_key: str = "action",
    seat_servo: tuple[float, float] | None = None,
) -> ProbabilisticActor:
    """The residual policy as a torchrl ``ProbabilisticActor`` reading :func:`residual_input_keys` and writing
    ``action_key`` (the residual, (7,) in [-1, 1]) and its ``action_log_prob``.

    ``obs_dims``: feature size of each observation key (e.g. ``{"proprio": 17, "tactile_features": 14,
    "base_action": 7}``). The deterministic action (``ExplorationType.DETERMINISTIC``) is ``tanh(loc)``:
    exactly 0 at initial weights, unless ``seat_servo`` = ``(gain, step_mm)`` adds a :class:`SeatServo` prior
    (which needs ``visual_target`` among the inputs): then training starts at base + servo.
    """
    keys = residual_input_keys(obs_dims)
    prior = None
    if seat_servo is not None:
        if "visual_target" not in keys:
            raise ValueError("the seat servo steers toward visual_target, which the observation lacks")
        prior = SeatServo(*seat_servo, input_index=keys.index("visual_target"))
    net = ResidualGaussian(_input_dim(obs_dims, keys), hidden, initial_std, prior)
    module = TensorDictModule(net, in_keys=list(keys), out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        out_keys=[action_key],
        spec=Bounded(-1.0, 1.0, (ACTION_DIM,)),
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0},
        return_log_prob=True,
    )


def make_critic(obs_dims: Mapping[str, int], hidden: Sequence[int] = DEFAULT_HIDDEN) -> ValueOperator:
    """The value function as a torchrl ``ValueOperator`` reading :func:`critic_input_keys` (privileged state
    included) and writing ``state_value`` (1,)."""
    keys = critic_input_keys(obs_dims)
    net = ConcatMLP(_input_dim(obs_dims, keys), 1, hidden)
    return ValueOperator(net, in_keys=list(keys))


def deterministic_residual(
    actor: ProbabilisticActor, observation: Mapping[str, np.ndarray], action_key: str = "action"
) -> np.ndarray:
    """The residual actor's deterministic action (7,) float32 for one gymnasium observation of
    :class:`~vtwam_gym.wrappers.ResidualActionWrapper` (for evaluation)."""
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    inputs = TensorDict(
        {key: torch.as_tensor(np.asarray(observation[key]), dtype=torch.float32) for key in actor.in_keys},
        batch_size=[],
    )
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return actor(inputs).get(action_key).numpy().astype(np.float32)

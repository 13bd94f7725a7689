"""Running a trained VT-WAM policy in an environment: observation conversion and receding-horizon
chunk execution. The one place this logic lives; evaluation and the residual-RL actor use it.

Receding horizon: the model predicts a chunk of ``action_horizon`` (16) actions from the current
observation; the executor plays the first ``execute_steps`` (default 8, i.e. 0.27 s at 30 Hz) of
them, then predicts a new chunk from the newest observation. Half a chunk keeps the policy
reacting to touch at ~3.75 Hz while each prediction still commits to a coherent motion.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from tensordict import TensorDict

from vtwam_policy.model import VTWAM
from vtwam_policy.tokenizers import tokenize_instruction

DEFAULT_EXECUTE_STEPS = 8


def observation_to_tensordict(
    observation: Mapping[str, np.ndarray],
    instruction_tokens: torch.Tensor,
    device: torch.device | str = "cpu",
) -> TensorDict:
    """One gymnasium observation (``wrist_rgb`` (128, 128, 3) uint8, ``tactile`` (6, 35, 20) mm,
    ``proprio`` (17,)) -> the model's observation TensorDict of batch size [1].

    ``instruction_tokens``: (L,) int64 (:func:`~vtwam_policy.tokenizers.tokenize_instruction`).
    """
    missing = [key for key in ("wrist_rgb", "proprio") if key not in observation]
    if missing:
        raise ValueError(f"observation lacks {missing}; the policy needs the wrist camera and proprio")
    entries = {
        "wrist_rgb": torch.as_tensor(np.asarray(observation["wrist_rgb"]), dtype=torch.uint8),
        "proprio": torch.as_tensor(np.asarray(observation["proprio"]), dtype=torch.float32),
        "instruction_tokens": torch.as_tensor(instruction_tokens, dtype=torch.long),
    }
    if "tactile" in observation:
        entries["tactile"] = torch.as_tensor(np.asarray(observation["tactile"]), dtype=torch.float32)
    return TensorDict({k: v.unsqueeze(0) for k, v in entries.items()}, batch_size=[1]).to(device)


class ChunkExecutor:
    """A frozen VT-WAM policy as a callable ``executor(obs) -> action`` (7,) float32 in [-1, 1].

    Args:
        model: a trained :class:`VTWAM` (put into eval mode; not modified).
        mode: inference mode, ``visual_cache`` or ``joint`` (see ``VTWAM.predict_action_chunk``).
        execute_steps: actions played from each chunk before replanning, 1..action_horizon.
        instruction: the task instruction (default: the model config's default instruction).
        num_inference_steps: Euler steps per chunk (default: the config's, 10).

    Call :meth:`reset` with the episode's seed at every episode start: it empties the chunk queue
    and reseeds the sampling noise, so a (model, seed) pair gives the same actions every time.
    After each replan, :attr:`last_chunk` holds the prediction (action, predicted touch, p_v, p_t).
    """

    def __init__(
        self,
        model: VTWAM,
        mode: str = "visual_cache",
        execute_steps: int = DEFAULT_EXECUTE_STEPS,
        instruction: str | None = None,
        num_inference_steps: int | None = None,
    ):
        horizon = model.config.action_horizon
        if not isinstance(execute_steps, int) or not 1 <= execute_steps <= horizon:
            raise ValueError(f"execute_steps must be an int in [1, {horizon}], got {execute_steps!r}")
        if mode not in ("visual_cache", "joint"):
            raise ValueError(f"mode must be 'visual_cache' or 'joint', got {mode!r}")
        self.model = model.eval()
        self.mode, self.execute_steps, self.num_inference_steps = mode, execute_steps, num_inference_steps
        self.device = model.action_mean.device
        config = model.config
        text = instruction if instruction is not None else config.default_instruction
        self.instruction_tokens = tokenize_instruction(text, config.instruction_length, config.instruction_vocab)
        self.generator = torch.Generator(device=self.device)
        self.last_chunk: TensorDict | None = None
        self.replans = 0
        self._queue: list[np.ndarray] = []

    def reset(self, seed: int = 0) -> None:
        self.generator.manual_seed(int(seed))
        self._queue, self.last_chunk, self.replans = [], None, 0

    def __call__(self, observation: Mapping[str, np.ndarray]) -> np.ndarray:
        if not self._queue:
            self._replan(observation)
        return self._queue.pop(0)

    def _replan(self, observation: Mapping[str, np.ndarray]) -> None:
        inputs = observation_to_tensordict(observation, self.instruction_tokens, self.device)
        chunk = self.model.predict_action_chunk(
            inputs, mode=self.mode, num_steps=self.num_inference_steps, generator=self.generator
        )
        actions = chunk["action"][0, : self.execute_steps].float().cpu().numpy()
        self._queue = [np.asarray(a, dtype=np.float32) for a in actions]
        self.last_chunk, self.replans = chunk, self.replans + 1

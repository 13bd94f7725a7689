"""A vector environment of one task with fewer processes and hand-offs per step: :class:`VTWAMVectorEnv`.

``gym.make_vec("VTWAM/<Task>-v0", num_envs=N)`` (the default ``vectorization_mode``, or
``"vector_entry_point"``) builds it; ``vectorization_mode="async"`` and ``"sync"`` build gymnasium's own vector
envs, which work too.

Why: gymnasium's ``AsyncVectorEnv`` runs every environment in a worker process that the main process wakes
through a pipe at every step and then waits for asleep, merging the results while the workers sleep.  A step
of N envs is done when the slowest of N + 1 processes, each just woken, has run; on a machine whose cores other
jobs share, a sleeping process gives its core away at every step.  Here the envs are split into one group per
core and the main process steps the first group itself while each other group steps in a worker process: one
process fewer to wait for, and the main process does an environment's work instead of sleeping.
Each side polls its pipe for up to :data:`SPIN_SECONDS` before it blocks: on a virtual machine a core that
halts while its process sleeps takes up to a millisecond to wake (measured here: a worker started 1.2 ms after
the main process sent it a step of 1.2 ms), and a step's wait for the other side is shorter than that.
Observations come back through shared memory (written in place by the workers, copied once in the main
process); rewards, flags and infos through the pipe (a few hundred bytes).  ``benchmarks/vector_throughput.py``
measures both against one environment and against two processes that never wait for each other.

Same behaviour as gymnasium's vector envs: ``AutoresetMode.NEXT_STEP`` (the step after an episode's end resets
that env: reward 0, both flags False), infos merged with ``VectorEnv._add_info`` (an ``_key`` mask beside each
entry), ``reset(seed=s)`` seeds env ``i`` with ``s + i``, and ``options["reset_mask"]`` resets only some envs.

The workers are started with multiprocessing's default method (``fork`` on Linux up to Python 3.13), as
gymnasium's ``AsyncVectorEnv`` starts its own, or the one ``context`` names (``"spawn"``, ``"forkserver"``: then
the calling script needs the ``if __name__ == "__main__":`` guard).  Each worker creates its environments, and
their OpenGL contexts at the first frame, itself; ``tests/test_vector.py`` checks it after the calling process
has rendered.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import time
import traceback
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from vtwam_gym import TASK_ENTRY_POINTS, task_name


class _EnvGroup:
    """The envs of one process: steps and resets them, writing their observations into the shared buffers."""

    def __init__(
        self, env_id: str, indices: range, env_kwargs: dict, buffers: dict, num_envs: int, autoreset: bool
    ) -> None:
        self.envs = [gym.make(env_id, **env_kwargs) for _ in indices]
        self.indices = indices
        self.autoreset_enabled = autoreset
        self.autoreset = [False] * len(indices)
        space = self.envs[0].observation_space
        self.observations = _buffer_views(buffers, space, num_envs)  # (num_envs, ...) each; this group writes its rows

    def reset(self, seeds: list, options: dict | None, mask: list[bool]) -> list[dict | None]:
        infos: list[dict | None] = []
        for k, (env, index) in enumerate(zip(self.envs, self.indices, strict=True)):
            if not mask[k]:
                infos.append(None)
                continue
            obs, info = env.reset(seed=seeds[k], options=options)
            self._write(index, obs)
            self.autoreset[k] = False
            infos.append(info)
        return infos

    def step(self, actions: np.ndarray) -> tuple[list[float], list[bool], list[bool], list[dict]]:
        rewards, terminated, truncated, infos = [], [], [], []
        for k, (env, index) in enumerate(zip(self.envs, self.indices, strict=True)):
            if self.autoreset[k]:  # NEXT_STEP autoreset, as gymnasium's vector envs do it
                obs, info = env.reset()
                reward, term, trunc = 0.0, False, False
            else:
                obs, reward, term, trunc, info = env.step(actions[k])
            self._write(index, obs)
            self.autoreset[k] = self.autoreset_enabled and bool(term or trunc)
            rewards.append(float(reward))
            terminated.append(bool(term))
            truncated.append(bool(trunc))
            infos.append(info)
        return rewards, terminated, truncated, infos

    def _write(self, index: int, obs: dict) -> None:
        for key, buffer in self.observations.items():
            buffer[index] = obs[key]

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _buffer_views(buffers: dict, space: gym.spaces.Dict, num_envs: int) -> dict[str, np.ndarray]:
    return {
        key: np.frombuffer(buffers[key], dtype=box.dtype).reshape(num_envs, *box.shape)
        for key, box in space.spaces.items()
    }


def _worker(env_id: str, indices: range, env_kwargs: dict, buffers: dict, num_envs: int, autoreset: bool, pipe) -> None:
    """A worker process's loop: run each command from the main process on its group and answer it."""
    group = None
    try:
        group = _EnvGroup(env_id, indices, env_kwargs, buffers, num_envs, autoreset)
        pipe.send(("ok", None))
        while True:
            _await(pipe)
            command, payload = pipe.recv()
            if command == "close":
                break
            try:
                answer = group.step(payload) if command == "step" else group.reset(*payload)
                pipe.send(("ok", answer))
            except Exception as error:  # noqa: BLE001  (re-raised in the main process)
                pipe.send(("error", _picklable(error)))
    except (EOFError, KeyboardInterrupt):
        pass
    except Exception as error:  # noqa: BLE001  (the group could not be made: reported to the main process)
        pipe.send(("error", _picklable(error)))
    finally:
        if group is not None:
            group.close()
        pipe.close()


SPIN_SECONDS = 0.002  # [s] how long a side polls for the other's message before it blocks (about two env steps)


def _await(pipe, spin_seconds: float = SPIN_SECONDS) -> None:
    """Return when ``pipe`` has a message: polled for up to ``spin_seconds`` (the core stays awake), then by a
    blocking wait."""
    deadline = time.perf_counter() + spin_seconds
    while time.perf_counter() < deadline:
        if pipe.poll():
            return
    pipe.poll(None)


def _picklable(error: Exception) -> Exception:
    try:
        multiprocessing.reduction.ForkingPickler.dumps(error)
        return error
    except Exception:  # noqa: BLE001
        return RuntimeError("".join(traceback.format_exception(error)))


def available_cores() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def default_groups(num_envs: int) -> int:
    """Processes a vector env of ``num_envs`` envs uses by default: one per core, at most one per env."""
    return max(1, min(num_envs, available_cores()))


class VTWAMVectorEnv(VectorEnv):
    """``num_envs`` copies of task ``env_id``, split into ``processes`` groups (default: one per core): the first
    group stepped in this process, each other in a worker process.

    Args:
        env_id: a task id (``"VTWAM/WipeBoard-v0"``).
        num_envs: number of environments.
        processes: number of groups (this process plus ``processes - 1`` workers); default :func:`default_groups`.
        context: multiprocessing start method of the workers (None: the platform's default).
        autoreset_mode: ``AutoresetMode.NEXT_STEP`` (gymnasium's default) or ``DISABLED`` (reset ended envs with
            ``reset(options={"reset_mask": ...})``; what torchrl's ``GymWrapper`` takes).
        **env_kwargs: passed to every ``gym.make(env_id, ...)`` (``camera=False``, ``max_episode_steps=...``).
    """

    metadata: dict[str, Any] = {"autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        env_id: str,
        num_envs: int,
        processes: int | None = None,
        context: str | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        **env_kwargs: Any,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        processes = default_groups(num_envs) if processes is None else int(processes)
        if not 1 <= processes <= num_envs:
            raise ValueError(f"processes must be in [1, num_envs={num_envs}], got {processes}")
        self.num_envs = num_envs
        self.env_id = env_id
        self.autoreset_mode = AutoresetMode(autoreset_mode)
        if self.autoreset_mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.DISABLED):
            raise ValueError(f"autoreset_mode must be NEXT_STEP or DISABLED, got {self.autoreset_mode}")
        self.metadata = {**self.metadata, "autoreset_mode": self.autoreset_mode}
        autoreset = self.autoreset_mode == AutoresetMode.NEXT_STEP
        self._workers: list[tuple[multiprocessing.Process, Any, range]] = []
        self._local: _EnvGroup | None = None

        probe = gym.make(env_id, **env_kwargs)  # the spaces (no GL context: the camera starts at the first frame)
        self.single_observation_space, self.single_action_space = probe.observation_space, probe.action_space
        self.render_mode = probe.render_mode
        probe.close()
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)

        context = multiprocessing.get_context(context)
        buffers = {
            key: context.RawArray(ctypes.c_uint8, num_envs * int(np.prod(box.shape)) * box.dtype.itemsize)
            for key, box in self.single_observation_space.spaces.items()
        }
        bounds = np.linspace(0, num_envs, processes + 1).round().astype(int)
        groups = [range(bounds[g], bounds[g + 1]) for g in range(processes)]
        try:
            for indices in groups[1:]:
                parent, child = context.Pipe()
                process = context.Process(
                    target=_worker,
                    daemon=True,
                    name=f"VTWAMVectorEnv-{indices.start}",
                    args=(env_id, indices, env_kwargs, buffers, num_envs, autoreset, child),
                )
                process.start()
                child.close()
                self._workers.append((process, parent, indices))
            self._local = _EnvGroup(env_id, groups[0], env_kwargs, buffers, num_envs, autoreset)
            self._observations = self._local.observations
            self._collect()  # each worker's "ok" once its envs exist
        except BaseException:
            self.close()
            raise
        self._rewards = np.zeros(num_envs, np.float64)
        self._terminated = np.zeros(num_envs, np.bool_)
        self._truncated = np.zeros(num_envs, np.bool_)

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        if seed is None or isinstance(seed, int):
            seed = [None if seed is None else seed + i for i in range(self.num_envs)]
        if len(seed) != self.num_envs:
            raise ValueError(f"seed must be an int or a list of {self.num_envs} seeds, got {len(seed)}")
        options = dict(options or {})
        mask = np.asarray(options.pop("reset_mask", np.ones(self.num_envs, np.bool_)))
        if mask.shape != (self.num_envs,) or mask.dtype != np.bool_ or not mask.any():
            raise ValueError(f"options['reset_mask'] must be a bool array ({self.num_envs},) with a True value")
        options = options or None

        def payload(indices: range):
            return [seed[i] for i in indices], options, mask[indices.start : indices.stop].tolist()

        for _, pipe, indices in self._workers:
            pipe.send(("reset", payload(indices)))
        infos_by_env = self._run_local(lambda: self._local.reset(*payload(self._local.indices)))
        infos: dict[str, Any] = {}
        for i, info in enumerate(infos_by_env):
            if info is not None:
                infos = self._add_info(infos, info, i)
        return self._copied_observations(), infos

    def step(self, actions):
        actions = np.asarray(actions)
        if actions.shape[:1] != (self.num_envs,):
            raise ValueError(f"actions must have a first dimension of {self.num_envs}, got shape {actions.shape}")
        for _, pipe, indices in self._workers:
            pipe.send(("step", actions[indices.start : indices.stop]))
        local = self._local.indices
        results = self._run_local(lambda: self._local.step(actions[local.start : local.stop]), step=True)
        rewards, terminated, truncated, infos_by_env = results
        self._rewards[:] = rewards
        self._terminated[:] = terminated
        self._truncated[:] = truncated
        infos: dict[str, Any] = {}
        for i, info in enumerate(infos_by_env):
            infos = self._add_info(infos, info, i)
        return (
            self._copied_observations(),
            self._rewards.copy(),
            self._terminated.copy(),
            self._truncated.copy(),
            infos,
        )

    def _run_local(self, call, step: bool = False):
        """Run ``call`` on this process's group while the workers run the command just sent, then the workers'
        answers, concatenated in env order (each a list per env; a step's answer is four such lists)."""
        error = None
        try:
            local = call()
        except Exception as caught:  # noqa: BLE001  (raised once the workers have answered, so the pipes stay in step)
            error, local = caught, None
        answers = self._collect()
        if error is not None:
            raise error
        parts = [local] + answers
        if step:
            return tuple(sum((part[field] for part in parts), []) for field in range(4))
        return sum(parts, [])

    def _collect(self) -> list:
        answers, error = [], None
        for process, pipe, _ in self._workers:
            try:
                _await(pipe)
                status, answer = pipe.recv()
            except EOFError:
                status, answer = (
                    "error",
                    RuntimeError(f"vector env worker {process.name} died (exit code {process.exitcode})"),
                )
            if status == "error":
                error = error or answer
            answers.append(answer)
        if error is not None:
            raise error
        return answers

    def _copied_observations(self) -> dict[str, np.ndarray]:
        return {key: buffer.copy() for key, buffer in self._observations.items()}

    def close_extras(self, **kwargs: Any) -> None:
        for _, pipe, _ in self._workers:
            try:
                pipe.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for process, pipe, _ in self._workers:
            process.join(timeout=10)
            if process.is_alive():
                process.terminate()
                process.join()
            pipe.close()
        self._workers = []
        if self._local is not None:
            self._local.close()
            self._local = None


def _creator(env_id: str):
    def make(num_envs: int = 1, **kwargs: Any) -> VTWAMVectorEnv:
        return VTWAMVectorEnv(env_id, num_envs, **kwargs)

    make.__name__ = make.__qualname__ = f"make_{task_name(env_id)}"
    make.__doc__ = f"``VTWAMVectorEnv({env_id!r}, num_envs, **kwargs)``: the task's registered vector_entry_point."
    return make


# Each task's vector_entry_point, registered by name ("vtwam_gym.vector:make_WipeBoard"): a string in the
# registry keeps the EnvSpec serialisable (EnvSpec.to_json refuses callables).
for _env_id in TASK_ENTRY_POINTS:
    globals()[f"make_{task_name(_env_id)}"] = _creator(_env_id)

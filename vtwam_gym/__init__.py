"""vtwam_gym: the VT-WAM paper's contact-rich tasks as gymnasium environments on MuJoCo.

``import vtwam_gym`` registers the task ids listed in :data:`TASKS` (``gymnasium.make("VTWAM/WipeVase-v0")``).
No torch is imported here.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
# Mesa's software rasteriser (llvmpipe, where there is no GPU) rasterises in the calling thread: a 128×128 frame
# is too small to gain from llvmpipe's worker threads, whose hand-offs cost more than they save (camera
# steps/s +10–17 % in benchmarks/env_throughput.py A/B runs), and one environment then uses one core, so
# vector envs in several processes do not oversubscribe the machine.  Only read when the first GL context is
# made; set LP_NUM_THREADS yourself to override.
os.environ.setdefault("LP_NUM_THREADS", "0")

import gymnasium as gym  # noqa: E402

TASK_ENTRY_POINTS: dict[str, str] = {
    "VTWAM/WipeVase-v0": "vtwam_gym.tasks.wipe_vase:WipeVaseEnv",
    "VTWAM/WipeBoard-v0": "vtwam_gym.tasks.wipe_board:WipeBoardEnv",
    "VTWAM/PeelCucumber-v0": "vtwam_gym.tasks.peel_cucumber:PeelCucumberEnv",
    "VTWAM/SwipeCard-v0": "vtwam_gym.tasks.swipe_card:SwipeCardEnv",
    "VTWAM/InsertPlug-v0": "vtwam_gym.tasks.insert_plug:InsertPlugEnv",
    "VTWAM/InsertTube-v0": "vtwam_gym.tasks.insert_tube:InsertTubeEnv",
}
TASKS: tuple[str, ...] = tuple(TASK_ENTRY_POINTS)
# Each task's horizon in control steps (30 Hz), stated here only: the registry's time limit and the env's
# ``max_episode_steps`` (which scales the dense reward's per-step terms) both read it.
MAX_EPISODE_STEPS: dict[str, int] = {
    "VTWAM/WipeVase-v0": 300,
    "VTWAM/WipeBoard-v0": 360,
    "VTWAM/PeelCucumber-v0": 300,
    "VTWAM/SwipeCard-v0": 300,
    "VTWAM/InsertPlug-v0": 300,
    "VTWAM/InsertTube-v0": 400,
}


def _register() -> None:
    for env_id, entry_point in TASK_ENTRY_POINTS.items():
        if env_id not in gym.registry:
            # vector_entry_point: what gym.make_vec(env_id, num_envs=N) builds by default (vtwam_gym.vector)
            gym.register(
                id=env_id,
                entry_point=entry_point,
                max_episode_steps=MAX_EPISODE_STEPS[env_id],
                vector_entry_point=f"vtwam_gym.vector:make_{task_name(env_id)}",
            )


def make_expert(env: gym.Env, tactile_feedback: bool = True):
    """The task's scripted expert for ``env`` (a callable ``expert(obs) -> action``).

    With ``tactile_feedback=False`` it runs the same plan open loop on the nominal geometry.
    """
    return env.unwrapped.make_expert(tactile_feedback=tactile_feedback)


def task_name(env_id: str) -> str:
    """Short name of a task id (``"VTWAM/WipeVase-v0"`` → ``"WipeVase"``); the inverse of :func:`task_id`."""
    return env_id.split("/")[-1].removesuffix("-v0")


TASK_NAMES: tuple[str, ...] = tuple(task_name(t) for t in TASKS)


def task_id(name: str) -> str:
    """Full id for a short task name (``"WipeVase"`` → ``"VTWAM/WipeVase-v0"``); full ids pass through."""
    if name in TASK_ENTRY_POINTS:
        return name
    full = f"VTWAM/{name}-v0"
    if full not in TASK_ENTRY_POINTS:
        raise ValueError(f"unknown task {name!r}; known: {', '.join(TASK_NAMES)}")
    return full


_register()

__all__ = ["TASKS", "TASK_NAMES", "make_expert", "task_id", "task_name"]

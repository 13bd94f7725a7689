"""Demonstration datasets: expert rollouts on disk and VT-WAM training windows.

Storage (one folder per dataset, ``FORMAT_VERSION`` 1)::

    <out>/
      dataset.json            metadata: format version, env id, instruction, collection settings, the
                              contact-label rule, one record per kept episode, the discarded failures
      stats.json              normalisation statistics (proprio (17,), action (7,), tactile (6,)),
                              computed once when the collection completes
      episodes/ep_000017/     one episode (env seed 17): a tensordict memmap folder
        episode.json          seed, length, score, disturbance plan, and size + CRC32 of every data file
        data/                 ``TensorDict.memmap`` output: meta.json + one ``<key>.memmap`` per key

An episode of ``T`` actions holds ``T + 1`` rows (batch size ``[T + 1]``): row ``t`` is the observation
``o_t`` and the action ``a_t`` the expert took from it; the last row is the final observation, with a
zero action and ``action_is_pad = True``.  Keys: ``wrist_rgb`` uint8 (128, 128, 3), ``tactile`` float32
(6, 35, 20) mm, ``proprio`` float32 (17,), ``action`` float32 (7,) in [-1, 1], ``action_is_pad`` bool,
``contact`` bool (the AVTAG label of the frame, :func:`contact_labels`), ``contact_force`` float32 N
(privileged, for analysis only, never a model input) and ``score`` float32 (the task metric so far).

Why per-episode tensordict memmap folders rather than one torchrl ``LazyMemmapStorage``: an episode is
the unit of atomic commit (written under a temporary name, then renamed), so an interrupted collection
resumes by keeping every complete folder and deleting half-written ones, without a preallocated maximum
size and without a shared cursor that several worker processes would have to agree on.  Reading stays
a memmap gather (batched per episode, never a Python loop per window).

Windows (:class:`DemoDataset`): every action step ``t`` of every episode starts one window.  Frame
``t + o`` past the final observation, or action ``t + k`` past the last action, repeats the last valid
row and is flagged in the ``*_is_pad`` masks; so are the action labels an approach-bump window cannot foresee
(:meth:`DemoDataset._unforeseen_labels`).  The window shape comes from a :class:`VTWAMConfig`
(``visual_offsets``, ``tactile_offsets``, ``action_horizon``) and the batch follows the data contract of
``VTWAM.loss`` (see ``docs/policy.md``).
"""

from __future__ import annotations

import atexit
import contextlib
import dataclasses
import fcntl
import hashlib
import json
import math
import multiprocessing
import os
import shutil
import time
import zlib
from collections.abc import Callable, Mapping
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from vtwam_policy.config import VTWAMConfig
from vtwam_policy.latents import FrameLatents
from vtwam_policy.model import compute_normalization
from vtwam_policy.tokenizers import tokenize_instruction

FORMAT_VERSION = 1
METADATA_FILE = "dataset.json"
STATS_FILE = "stats.json"
EPISODES_DIR = "episodes"
EPISODE_RECORD = "episode.json"
EPISODE_DATA = "data"
TEMP_PREFIX = ".tmp-"

#: AVTAG contact label: the tangential load the held tool puts on the pads changes by more than this
#: from the episode's first (pre-contact) frame [N].  Measured on WipeVase expert rollouts (6 seeds, 906
#: steps, half with disturbances and sensor noise): free-space motion changes the load by at most
#: 0.27 N (accelerations, grasp settling), and every step with a privileged sponge-vase force above
#: 0.5 N changes it by more than 0.5 N.
CONTACT_LOAD_THRESHOLD_N = 0.5

#: per-row shape and dtype of every stored key
EPISODE_KEYS: dict[str, tuple[tuple[int, ...], torch.dtype]] = {
    "wrist_rgb": ((128, 128, 3), torch.uint8),
    "tactile": ((6, 35, 20), torch.float32),
    "proprio": ((17,), torch.float32),
    "action": ((7,), torch.float32),
    "action_is_pad": ((), torch.bool),
    "contact": ((), torch.bool),
    "contact_force": ((), torch.float32),
    "score": ((), torch.float32),
}


#: demonstrations per task (the paper's protocol)
DEFAULT_DEMONSTRATIONS = 100

#: collection settings added after the first format-1 datasets, with the value those were collected with
#: (a folder without the key is a collection with that value, so it still resumes)
SETTING_DEFAULTS: dict[str, Any] = {"action_noise": 0.0, "noise_correlation": 0.0, "approach_bump_mm": 0.0}


class DatasetError(ValueError):
    """A dataset file is missing, truncated, corrupted or of another format version."""


# ------------------------------------------------------------------------------ contact labels


def contact_labels(
    tactile: np.ndarray | torch.Tensor,
    taxel_shear_stiffness: float,
    threshold_n: float = CONTACT_LOAD_THRESHOLD_N,
) -> np.ndarray:
    """AVTAG contact labels of an episode's tactile frames: bool (T,).

    ``tactile`` (T, 6, 35, 20) mm, frame 0 taken before any contact with the world (every task starts
    with the tool held in free space).  A held tool always indents the pads (the grasp), so the
    indentation itself says nothing about touching the world; what a touch changes is the load the tool
    transmits to the pads.  The label of frame ``t`` is ``‖L_t − L_0‖ > threshold_n`` with ``L`` the
    pads' tangential load [N] (:func:`vtwam_gym.experts.shear_load`, signed shear times the per-taxel
    shear stiffness [N/mm]).  Differencing against frame 0 removes the tool's weight and any per-episode
    sensor bias.  A load purely along the gripper's closing axis (normal to both pads) is not seen; none
    of the six tasks pushes the tool that way.
    """
    from vtwam_gym.experts import shear_load

    frames = tactile.numpy() if isinstance(tactile, torch.Tensor) else np.asarray(tactile)
    if frames.ndim != 4 or frames.shape[1] != 6:
        raise ValueError(f"tactile must have shape (T, 6, rows, cols), got {frames.shape}")
    if len(frames) == 0:
        return np.zeros(0, dtype=bool)
    loads = np.stack([shear_load(frame, taxel_shear_stiffness) for frame in frames])
    return np.linalg.norm(loads - loads[0], axis=1) > threshold_n


# ------------------------------------------------------------------------------ file helpers


def _atomic_write_json(path: Path, payload: Any) -> None:
    """Write ``payload`` as JSON into a temporary file beside ``path``, then rename it over ``path``."""
    temporary = path.with_name(f"{TEMP_PREFIX}{path.name}.{os.getpid()}")
    temporary.write_text(json.dumps(payload, indent=1, sort_keys=True))
    os.replace(temporary, path)


def _read_json(path: Path, what: str) -> dict:
    if not path.is_file():
        raise DatasetError(f"{what} file {path} is missing")
    try:
        payload = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise DatasetError(f"{what} file {path} is corrupted (not valid JSON: {error})") from error
    if not isinstance(payload, dict):
        raise DatasetError(f"{what} file {path} is corrupted (expected a JSON object)")
    return payload


def _crc32_file(path: Path, chunk_bytes: int = 1 << 24) -> int:
    crc = 0
    with open(path, "rb") as handle:
        while chunk := handle.read(chunk_bytes):
            crc = zlib.crc32(chunk, crc)
    return crc


def _dtype_size(dtype: torch.dtype) -> int:
    return torch.empty((), dtype=dtype).element_size()


def _row_words(frames: torch.Tensor) -> np.ndarray:
    """A (N, ...) tensor as a (N, words) numpy view in the widest integer type that divides a row's bytes."""
    flat = frames.reshape(frames.shape[0], -1).view(torch.uint8).numpy()
    for word in (np.int64, np.int32, np.int16):
        if flat.shape[1] % np.dtype(word).itemsize == 0:
            return flat.view(word)
    return flat


def disk_usage_bytes(path: str | os.PathLike) -> int:
    """Bytes that the files under ``path`` occupy on disk (allocated blocks, like ``du``)."""
    total = 0
    for root, _, files in os.walk(path):
        for name in files:
            total += os.stat(os.path.join(root, name)).st_blocks * 512
    return total


# ------------------------------------------------------------------------------ episode files


@contextlib.contextmanager
def atomic_folder(final: Path):
    """Yield a new temporary folder beside ``final`` (named ``TEMP_PREFIX…``, so a scan can tell it from a
    finished one); rename it to ``final`` when the block ends, remove it when the block raises."""
    temporary = final.parent / f"{TEMP_PREFIX}{final.name}.{os.getpid()}"
    shutil.rmtree(temporary, ignore_errors=True)
    temporary.mkdir(parents=True)
    try:
        yield temporary
    except BaseException:
        shutil.rmtree(temporary, ignore_errors=True)
        raise
    os.rename(temporary, final)


def _write_episode(episodes_dir: Path, record: dict, steps: TensorDict) -> Path:
    """Write one episode under a temporary folder, checksum it, then rename it into place."""
    final = episodes_dir / _episode_dirname(record["seed"])
    with atomic_folder(final) as temporary:
        steps.memmap(temporary / EPISODE_DATA, num_threads=0)
        files = {}
        for key in steps.keys():
            data_file = temporary / EPISODE_DATA / f"{key}.memmap"
            files[key] = {
                "shape": list(steps[key].shape),
                "dtype": str(steps[key].dtype).removeprefix("torch."),
                "bytes": data_file.stat().st_size,
                "crc32": _crc32_file(data_file),
            }
        _atomic_write_json(temporary / EPISODE_RECORD, {**record, "format_version": FORMAT_VERSION, "files": files})
    return final


def _episode_dirname(seed: int) -> str:
    return f"ep_{seed:06d}"


def _validate_episode(directory: Path, verify_checksums: bool) -> dict:
    """Read and check one episode folder; returns its record.  Raises :class:`DatasetError`."""
    if not directory.is_dir():
        raise DatasetError(f"episode folder {directory} is missing")
    record_path = directory / EPISODE_RECORD
    record = _read_json(record_path, "episode record")
    if record.get("format_version") != FORMAT_VERSION:
        raise DatasetError(
            f"episode record {record_path} has format_version {record.get('format_version')!r}, "
            f"this library reads {FORMAT_VERSION}"
        )
    try:
        length, files = int(record["length"]), record["files"]
    except (KeyError, TypeError, ValueError) as error:
        raise DatasetError(f"episode record {record_path} is corrupted (missing field {error})") from error
    missing_keys = sorted(set(EPISODE_KEYS) - set(files))
    if missing_keys:
        raise DatasetError(f"episode record {record_path} lists no file for {missing_keys}")
    # tensordict's own index (so that TensorDict.load_memmap reads the folder too) must agree.
    index = _read_json(directory / EPISODE_DATA / "meta.json", "episode data index")
    for key in EPISODE_KEYS:
        if not isinstance(index.get(key), dict) or index[key].get("shape") != files[key].get("shape"):
            raise DatasetError(f"episode data index {directory / EPISODE_DATA / 'meta.json'} disagrees about {key!r}")
    for key, (row_shape, dtype) in EPISODE_KEYS.items():
        path = directory / EPISODE_DATA / f"{key}.memmap"
        expected_shape = [length + 1, *row_shape]
        if files[key].get("shape") != expected_shape:
            raise DatasetError(f"{path}: recorded shape {files[key].get('shape')} != expected {expected_shape}")
        expected_bytes = math.prod(expected_shape) * _dtype_size(dtype)
        if not path.is_file():
            raise DatasetError(f"episode data file {path} is missing")
        size = path.stat().st_size
        if size != expected_bytes:
            raise DatasetError(
                f"episode data file {path} is truncated or padded: {size} bytes, expected {expected_bytes}"
            )
        if verify_checksums and _crc32_file(path) != files[key].get("crc32"):
            raise DatasetError(f"episode data file {path} is corrupted (CRC32 mismatch)")
    return record


_NUMPY_DTYPES = {torch.uint8: np.uint8, torch.float32: np.float32, torch.bool: np.bool_}


def _map_episode(directory: Path, length: int) -> TensorDict:
    """The episode's data files as a TensorDict of batch size [length + 1], memory-mapped copy-on-write:
    reads come from the page cache, and in-place edits by a caller stay in memory, never reach the file."""
    tensors = {}
    for key, (row_shape, dtype) in EPISODE_KEYS.items():
        path = directory / EPISODE_DATA / f"{key}.memmap"
        try:
            array = np.memmap(path, dtype=_NUMPY_DTYPES[dtype], mode="c", shape=(length + 1, *row_shape))
        except (OSError, ValueError) as error:
            raise DatasetError(f"episode data file {path} cannot be mapped: {error}") from error
        tensors[key] = torch.from_numpy(array)
    return TensorDict(tensors, batch_size=[length + 1])


# ------------------------------------------------------------------------------ collection


def is_disturbed_attempt(attempt: int, disturbed_fraction: float) -> bool:
    """Whether attempt ``attempt`` (0, 1, …) runs with disturbances: ``floor(n · fraction + 1/2)`` of any
    first ``n`` attempts, spread evenly (fraction 0.3 disturbs attempts 1, 4, 8, 11, 14, 18, …)."""

    def share(n: int) -> int:
        return math.floor(n * disturbed_fraction + 0.5 + 1e-9)

    return share(attempt + 1) > share(attempt)


def _make_env(env_id: str):
    """A new environment with the wrist camera (its GL context belongs to the calling process)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import gymnasium as gym

    import vtwam_gym  # noqa: F401  (registers the ids)

    return gym.make(env_id, camera=True)


#: This process's environment of each task, made at its first episode and reused by the next ones (a new one
#: costs ~0.3 s; an episode is a function of its seed alone, whatever the env ran before:
#: tests/test_episode_determinism.py).
_ENVS: dict[str, Any] = {}


def _env(env_id: str):
    env = _ENVS.get(env_id)
    if env is None:
        env = _ENVS[env_id] = _make_env(env_id)
    return env


def close_envs() -> None:
    """Close the environments this process keeps for :func:`run_expert_episode` (a later episode makes anew)."""
    while _ENVS:
        _ENVS.popitem()[1].close()


atexit.register(close_envs)  # (a worker process's environment, closed when the process exits)


def _mm_per_translation_unit() -> float:
    """How far [mm] a translation command of 1 moves the commanded pose in one step (5 mm)."""
    from vtwam_gym.control import ControllerLimits

    return 1000.0 * ControllerLimits().max_delta_pos


BUMP_FIRST_STEP, BUMP_LAST_STEP = 4, 24  # the approach bump's start step (the tool is still in the air)


@dataclasses.dataclass(frozen=True)
class ActionNoise:
    """DART-style execution noise (Laskey et al., 2017): the collector executes the expert's action plus an
    AR(1) Gaussian perturbation on the arm's six dimensions. The expert is closed-loop, so the data then holds
    states off its nominal path (too deep, too hard, beside the hole) together with the expert's response there,
    which is what a policy that drifts needs to imitate. The gripper command is never perturbed (a drop ends
    the episode).

    The label is the expert's *intended* step, ``clip(a_t + δ_{t-1})``, not its raw action ``a_t``: actions
    move the controller's commanded pose, so after a perturbation ``δ_{t-1}`` the expert's next action also
    undoes it (``a_t = intent_t - δ_{t-1}``), and the commanded pose is not in the observation, so that part
    is noise a policy cannot predict. Labelled with raw actions, 100 WipeBoard demonstrations under std 0.3
    trained to a final action loss of 1.20 (0.18 without noise) and a policy that scored 0.000 on 40
    validation trials.

    ``std``: stationary standard deviation of the perturbation in action units ([-1, 1] spans ±5 mm and
    ±0.05 rad per step, so 0.3 is 1.5 mm); 0 turns it off. ``correlation``: AR(1) coefficient ρ per
    control step, ``ε_t = ρ ε_{t-1} + sqrt(1 - ρ²) · std · ξ_t`` (0: white noise; 0.8: ~5-step drifts).

    ``bump_mm`` (instead of the AR(1) noise; 0 turns it off): one sideways shove per episode. At a step drawn
    from [:data:`BUMP_FIRST_STEP`, :data:`BUMP_LAST_STEP`] (on the way down, before the first contact: the
    experts first touch at steps 26-47; on InsertPlug the tip is within 20 mm of the face from step ~17),
    the executed xy command is replaced for ``ceil(bump_mm / 5 mm)`` steps by a push of ``bump_mm`` in all, in a
    random direction; z and rotation stay the expert's. The expert tracks its target, so afterwards it moves
    back, and its raw actions are the labels: the correction is visible in the observation (the tool sits off
    its target by up to ``bump_mm``), unlike the one-step undo of the AR(1) noise. This puts into the data what
    the imitation policies never saw: being beside the hole after the approach, and moving back over it.
    """

    std: float = 0.0
    correlation: float = 0.0
    bump_mm: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.std) and self.std >= 0.0):
            raise ValueError(f"action noise std must be a finite number >= 0, got {self.std!r}")
        if not 0.0 <= self.correlation < 1.0:
            raise ValueError(f"action noise correlation must be in [0, 1), got {self.correlation!r}")
        if self.std == 0.0:  # no noise has no correlation: every noise-free collection has the same settings
            object.__setattr__(self, "correlation", 0.0)
        if not (math.isfinite(self.bump_mm) and self.bump_mm >= 0.0):
            raise ValueError(f"approach bump must be a finite number of mm >= 0, got {self.bump_mm!r}")
        if self.bump_mm and self.std:
            raise ValueError("action noise and an approach bump are exclusive (their labels differ)")

    @property
    def intent_labels(self) -> bool:
        """Whether the stored label is the expert's intended step (AR(1) noise) rather than its raw action."""
        return self.std > 0.0

    @classmethod
    def of_collection(cls, collection: Mapping[str, Any]) -> ActionNoise:
        """The noise a dataset's ``collection`` settings (``dataset.json``) record; none for folders written
        before the setting existed (:data:`SETTING_DEFAULTS`)."""
        settings = SETTING_DEFAULTS | dict(collection)
        return cls(settings["action_noise"], settings["noise_correlation"], settings["approach_bump_mm"])

    def sampler(self, seed: int) -> Callable[[np.ndarray], np.ndarray]:
        """A function ``executed = perturb(action)`` for one episode, seeded by the episode's env seed (the
        same seed perturbs the same way). The identity when ``std`` and ``bump_mm`` are 0."""
        if self.bump_mm:
            return self._bump_sampler(seed)
        if self.std == 0.0:
            return lambda action: action
        from vtwam_gym.env import ARM_ACTION_DIM

        rng = np.random.default_rng([int(seed), 0xDA27])
        innovation = self.std * math.sqrt(1.0 - self.correlation**2)
        state = self.std * rng.standard_normal(ARM_ACTION_DIM)  # starts from the stationary distribution

        def perturb(action: np.ndarray) -> np.ndarray:
            nonlocal state
            executed = action.copy()
            executed[:ARM_ACTION_DIM] = np.clip(action[:ARM_ACTION_DIM] + state, -1.0, 1.0)
            state = self.correlation * state + innovation * rng.standard_normal(ARM_ACTION_DIM)
            return executed

        return perturb

    def _bump_plan(self, seed: int) -> tuple[int, int, float]:
        """The episode's shove: (first step, number of steps, direction [rad] in the xy plane)."""
        rng = np.random.default_rng([int(seed), 0xB0B])
        start = int(rng.integers(BUMP_FIRST_STEP, BUMP_LAST_STEP + 1))
        return start, math.ceil(self.bump_mm / _mm_per_translation_unit()), float(rng.uniform(0.0, 2.0 * math.pi))

    def bump_steps(self, seed: int) -> tuple[int, int] | None:
        """The steps ``[first, end)`` whose executed xy command the episode of env seed ``seed`` replaces by its
        shove, or None without an approach bump."""
        if not self.bump_mm:
            return None
        start, steps, _ = self._bump_plan(seed)
        return start, start + steps

    def _bump_sampler(self, seed: int) -> Callable[[np.ndarray], np.ndarray]:
        start, steps, angle = self._bump_plan(seed)
        push = self.bump_mm / steps / _mm_per_translation_unit() * np.array([math.cos(angle), math.sin(angle)])
        step = 0

        def perturb(action: np.ndarray) -> np.ndarray:
            nonlocal step
            executed = action.copy()
            if start <= step < start + steps:
                executed[:2] = push
            step += 1
            return executed

        return perturb


def run_expert_episode(
    env_id: str, seed: int, disturbed: bool, noise: ActionNoise = ActionNoise()
) -> tuple[dict, TensorDict]:
    """Roll out the task's expert for one episode, in this process's environment of the task, executing its
    actions perturbed by ``noise`` (none by default) and recording its intended ones (:class:`ActionNoise`).

    Returns ``(record, steps)``: the record (seed, length T, final score, success, disturbance plan) and
    the episode TensorDict of batch size [T + 1] described in the module docstring.
    """
    import vtwam_gym

    env = _env(env_id)
    return _rollout(env, vtwam_gym.make_expert(env, tactile_feedback=True), seed, disturbed, noise)


def _rollout(
    env, expert, seed: int, disturbed: bool, noise: ActionNoise = ActionNoise(), rewards: list | None = None
) -> tuple[dict, TensorDict]:
    """The collection's control loop for one episode (see :func:`run_expert_episode`). An environment made with
    ``camera=False`` gives episodes without ``wrist_rgb``; ``rewards``, if given, receives every step's reward
    (the stored format keeps none)."""
    obs, info = env.reset(seed=seed, options={"disturbance": disturbed})
    perturb = noise.sampler(seed)
    frame_keys = [key for key in ("wrist_rgb", "tactile", "proprio") if key in obs]
    rows: dict[str, list] = {key: [] for key in (*frame_keys, "action")}
    contact_force, score = [info["contact_force"]], [info["score"]]
    offset = None  # executed minus expert action of the last step (ActionNoise: the label is the intent)
    while True:
        action = np.asarray(expert(obs), dtype=np.float32)
        for key in frame_keys:
            rows[key].append(obs[key])
        rows["action"].append(action if offset is None else np.clip(action + offset, -1.0, 1.0))
        executed = perturb(action)
        offset = executed - action if noise.intent_labels else None
        obs, reward, terminated, truncated, info = env.step(executed)
        if rewards is not None:
            rewards.append(float(reward))
        contact_force.append(info["contact_force"])
        score.append(info["score"])
        if terminated or truncated:
            break
    for key in frame_keys:
        rows[key].append(obs[key])
    rows["action"].append(np.zeros_like(rows["action"][0]))
    length = len(rows["action"]) - 1
    tactile = np.stack(rows["tactile"])
    stiffness = env.unwrapped.sensor_config.taxel_shear_stiffness
    action_is_pad = np.zeros(length + 1, dtype=bool)
    action_is_pad[-1] = True
    steps = TensorDict(
        {
            **({"wrist_rgb": torch.from_numpy(np.stack(rows["wrist_rgb"]))} if "wrist_rgb" in rows else {}),
            "tactile": torch.from_numpy(tactile),
            "proprio": torch.from_numpy(np.stack(rows["proprio"]).astype(np.float32)),
            "action": torch.from_numpy(np.clip(np.stack(rows["action"]), -1.0, 1.0)),
            "action_is_pad": torch.from_numpy(action_is_pad),
            "contact": torch.from_numpy(contact_labels(tactile, stiffness)),
            "contact_force": torch.tensor(contact_force, dtype=torch.float32),
            "score": torch.tensor(score, dtype=torch.float32),
        },
        batch_size=[length + 1],
    )
    record = {
        "seed": int(seed),
        "length": length,
        "score": float(info["score"]),
        "is_success": bool(info["is_success"]),
        "disturbed": bool(disturbed),
        "disturbance": info["disturbance"],
        "tool_dropped": bool(info.get("tool_dropped", False)),
        "physics_unstable": bool(info.get("physics_unstable", False)),
        "truncated": bool(truncated),
        "action_noise_std": noise.std,
        "contact_steps": int(steps["contact"][:length].sum()),
        "taxel_shear_stiffness_n_per_mm": float(stiffness),
    }
    return record, steps


def _collect_attempt(
    env_id: str, episodes_dir: str, seed: int, disturbed: bool, keep_failed: bool, noise: ActionNoise
) -> dict:
    """Worker job: one expert episode, written to disk if it is kept; returns its record."""
    start = time.perf_counter()
    record, steps = run_expert_episode(env_id, seed, disturbed, noise)
    record["kept"] = bool(record["is_success"] or keep_failed)
    if record["kept"]:
        _write_episode(Path(episodes_dir), record, steps)
    record["wall_s"] = time.perf_counter() - start
    return record


class _InProcessExecutor:
    """``workers=1``: run jobs in this process (no process start-up cost, same code path)."""

    def submit(self, fn, *args) -> Future:
        future: Future = Future()
        try:
            future.set_result(fn(*args))
        except BaseException as error:  # handed to the caller through result(), as a pool would
            future.set_exception(error)
        return future

    def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
        pass


LOCK_FILE = ".collect.lock"


class LockedError(RuntimeError):
    """Another live process holds the lock file (:func:`process_lock`)."""


@contextlib.contextmanager
def process_lock(path: str | os.PathLike, what: str):
    """Hold the lock file ``path`` while the block runs: a second process (or a second call in this one) asking
    for it meanwhile gets a :class:`LockedError` naming ``what`` and the owner's process id.

    An exclusive ``flock`` on the open file, which the kernel releases when its holder dies, so a killed
    holder leaves no stale lock, and a file left behind by one is simply taken. After locking, the path must
    still name the locked file (a holder that was just releasing may have unlinked it); otherwise retry."""
    path = Path(path)
    while True:
        descriptor = os.open(path, os.O_CREAT | os.O_RDWR, 0o644)
        try:
            fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = os.pread(descriptor, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(descriptor)
            raise LockedError(f"{what} is being worked on by process {owner} (lock file {path})") from None
        try:
            current = os.stat(path).st_ino == os.fstat(descriptor).st_ino
        except FileNotFoundError:
            current = False
        if current:
            break
        os.close(descriptor)
    os.ftruncate(descriptor, 0)
    os.write(descriptor, str(os.getpid()).encode())
    try:
        yield
    finally:
        path.unlink(missing_ok=True)  # before the unlock, so that no one locks a file that is about to go
        os.close(descriptor)


def _collection_lock(out: Path):
    """``out/.collect.lock``: a second collection into the same folder would delete the first one's
    half-written episodes; it is refused."""
    return process_lock(out / LOCK_FILE, f"the collection in {out}")


def _settings(
    env_id: str, episodes: int, disturbed_fraction: float, keep_failed: bool, seed: int, noise: ActionNoise
) -> dict:
    return {
        "env_id": env_id,
        "episodes_requested": episodes,
        "disturbed_fraction": disturbed_fraction,
        "keep_failed": keep_failed,
        "base_seed": seed,
        "action_noise": noise.std,
        "noise_correlation": noise.correlation,
        "approach_bump_mm": noise.bump_mm,
    }


def _check_resumable(out: Path, settings: dict) -> dict | None:
    """The previous metadata of ``out`` if it is a collection with the same settings, else None."""
    path = out / METADATA_FILE
    if not path.exists():
        return None
    previous = _read_json(path, "dataset metadata")
    if previous.get("format_version") != FORMAT_VERSION:
        raise DatasetError(f"{path} has format_version {previous.get('format_version')!r}; cannot resume into it")
    old = SETTING_DEFAULTS | previous.get("collection", {})
    changed = {k: (old.get(k), v) for k, v in settings.items() if k != "episodes_requested" and old.get(k) != v}
    if changed:
        raise ValueError(f"{out} holds a collection with other settings {changed} (old, new); use another --out")
    return previous


def _scan_episodes(episodes_dir: Path) -> dict[int, dict]:
    """Complete episode folders by seed; half-written (temporary) folders are deleted."""
    complete = {}
    for entry in sorted(episodes_dir.iterdir()):
        if entry.name.startswith(TEMP_PREFIX):
            shutil.rmtree(entry, ignore_errors=True)
        elif entry.is_dir() and entry.name.startswith("ep_"):
            record = _validate_episode(entry, verify_checksums=False)
            complete[int(record["seed"])] = record
    return complete


def _write_metadata(out: Path, settings: dict, kept: dict[int, dict], failed: dict[int, dict], **extra) -> dict:
    import vtwam_gym
    from vtwam_gym.sensors.xense import XenseConfig

    env_id = settings["env_id"]
    stiffness = {r.get("taxel_shear_stiffness_n_per_mm", XenseConfig().taxel_shear_stiffness) for r in kept.values()}
    episodes = [
        {k: v for k, v in record.items() if k not in ("files", "format_version", "wall_s")}
        | {"dir": f"{EPISODES_DIR}/{_episode_dirname(seed)}"}
        for seed, record in sorted(kept.items())
    ]
    metadata = {
        "format_version": FORMAT_VERSION,
        "env_id": env_id,
        "task": vtwam_gym.task_name(env_id),
        "instruction": _instruction(env_id),
        "control_hz": 30,
        "collection": settings,
        "expert": {"tactile_feedback": True},
        "contact_label": {
            "rule": "norm(shear_load(tactile_t) - shear_load(tactile_0)) > threshold_n",
            "threshold_n": CONTACT_LOAD_THRESHOLD_N,
            "taxel_shear_stiffness_n_per_mm": stiffness.pop() if len(stiffness) == 1 else sorted(stiffness),
        },
        "keys": {
            k: {"row_shape": list(s), "dtype": str(d).removeprefix("torch.")} for k, (s, d) in EPISODE_KEYS.items()
        },
        "num_episodes": len(episodes),
        "num_steps": int(sum(r["length"] for r in episodes)),
        "episodes": episodes,
        "failed_discarded": [failed[s] for s in sorted(failed)],
        "vtwam_gym_tasks": list(vtwam_gym.TASKS),
        **extra,
    }
    _atomic_write_json(out / METADATA_FILE, metadata)
    return metadata


def _instruction(env_id: str) -> str:
    """The task's language instruction (a class attribute of its env), without building a scene."""
    import importlib

    import gymnasium as gym

    import vtwam_gym  # noqa: F401  (registers the ids)

    entry_point = gym.spec(env_id).entry_point
    if callable(entry_point):
        return entry_point.instruction
    module, name = entry_point.split(":")
    return getattr(importlib.import_module(module), name).instruction


def collect_demonstrations(
    task: str,
    episodes: int,
    out: str | os.PathLike,
    disturbed_fraction: float = 0.3,
    workers: int = 2,
    keep_failed: bool = False,
    seed: int = 0,
    max_attempts: int | None = None,
    progress: Callable[[int, int, int], None] | None = None,
    noise: ActionNoise = ActionNoise(),
) -> dict:
    """Collect ``episodes`` kept expert demonstrations of ``task`` into the dataset folder ``out``.

    Attempt ``j`` runs env seed ``seed + j``, with disturbances on when :func:`is_disturbed_attempt`
    says so (a share ``disturbed_fraction`` of the attempts).  An attempt that does not succeed
    (``info["is_success"]`` false at its end) is discarded unless ``keep_failed``; new attempts are
    drawn until ``episodes`` are kept or ``max_attempts`` (default ``3 · episodes + 10``) have run.
    ``workers`` processes roll out episodes, each process all of its episodes in one environment of its own
    (``workers=1`` runs them in this process, and closes its environment at the end).  A lock file refuses a
    second collection into the same ``out`` meanwhile.
    Rerun on the same ``out`` after an interruption, it keeps every complete episode, deletes
    half-written ones and skips seeds already tried.  ``progress(kept, failed, episodes)`` is called
    once at the start and after every attempt.  ``noise`` perturbs the executed actions (DART-style,
    :class:`ActionNoise`; the stored actions are the expert's intended steps).  When done it writes
    ``stats.json`` and the final ``dataset.json`` and returns a summary dict (counts, wall time, size on disk).
    """
    import vtwam_gym

    if not isinstance(episodes, int) or episodes <= 0:
        raise ValueError(f"episodes must be a positive int, got {episodes!r}")
    if not 0.0 <= disturbed_fraction <= 1.0:
        raise ValueError(f"disturbed_fraction must be in [0, 1], got {disturbed_fraction!r}")
    if not isinstance(workers, int) or workers <= 0:
        raise ValueError(f"workers must be a positive int, got {workers!r}")
    max_attempts = 3 * episodes + 10 if max_attempts is None else max_attempts
    env_id = vtwam_gym.task_id(task)
    out = Path(out)
    settings = _settings(env_id, episodes, disturbed_fraction, keep_failed, seed, noise)
    previous = _check_resumable(out, settings)
    episodes_dir = out / EPISODES_DIR
    episodes_dir.mkdir(parents=True, exist_ok=True)
    with _collection_lock(out):
        return _collect(out, settings, previous, episodes, workers, max_attempts, progress)


def ensure_demonstrations(
    task: str,
    out: str | os.PathLike,
    episodes: int | None = None,
    progress: bool = True,
    noise: ActionNoise | None = None,
) -> None:
    """Make sure ``out`` holds a complete collection of at least ``episodes`` demonstrations of ``task``
    (any number when None); otherwise collect up to ``episodes`` (default 100, the paper's protocol) there,
    two workers at most, with a progress bar. An interrupted or smaller collection is resumed, not
    overwritten. ``noise``: the execution noise the folder must hold (ValueError if it holds another);
    None accepts the folder's and collects a new one without noise."""
    metadata_path = Path(out) / METADATA_FILE
    metadata = json.loads(metadata_path.read_text()) if metadata_path.is_file() else {}
    held = ActionNoise.of_collection(metadata.get("collection", {}))
    if noise is None:  # whatever the folder was collected with; a new folder without noise
        noise = held
    elif metadata and held != noise:
        raise ValueError(
            f"{out} holds demonstrations collected with action noise std {held.std}, correlation "
            f"{held.correlation}, approach bump {held.bump_mm} mm; asked for {noise.std}, {noise.correlation}, "
            f"{noise.bump_mm} mm: use another folder"
        )
    if metadata.get("complete") and metadata.get("num_episodes", 0) >= (episodes or 1):
        return
    from tqdm import tqdm

    episodes = episodes or DEFAULT_DEMONSTRATIONS
    print(f"collecting {episodes} demonstrations of {task} into {out}")
    bar = tqdm(total=episodes, unit="episode", desc=f"collect {task}", disable=not progress)

    def report(kept: int, failed: int, total: int) -> None:
        bar.n = kept
        bar.set_postfix(failed=failed, refresh=False)
        bar.refresh()

    try:
        collect_demonstrations(task, episodes, out, workers=min(2, os.cpu_count() or 1), progress=report, noise=noise)
    finally:
        bar.close()


def _collect(
    out: Path,
    settings: dict,
    previous: dict | None,
    episodes: int,
    workers: int,
    max_attempts: int,
    progress: Callable[[int, int, int], None] | None,
) -> dict:
    """The body of :func:`collect_demonstrations`, run while holding the folder's lock."""
    env_id, seed = settings["env_id"], settings["base_seed"]
    disturbed_fraction, keep_failed = settings["disturbed_fraction"], settings["keep_failed"]
    noise = ActionNoise.of_collection(settings)
    episodes_dir = out / EPISODES_DIR
    kept = _scan_episodes(episodes_dir)
    failed = {int(r["seed"]): r for r in (previous or {}).get("failed_discarded", [])}
    resumed = {"kept": len(kept), "failed": len(failed)}
    start = time.perf_counter()
    if progress:
        progress(len(kept), len(failed), episodes)

    tried = set(kept) | set(failed)
    pending = (j for j in range(max_attempts) if seed + j not in tried)
    executor = (
        _InProcessExecutor()
        if workers == 1
        else ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))
    )
    in_flight: set[Future] = set()
    # Two queued jobs per worker keep the processes busy; in-process, one job at a time so that every
    # attempt is committed and reported before the next one starts.
    max_in_flight = 1 if workers == 1 else 2 * workers
    try:
        while True:
            while (
                len(kept) + len(in_flight) < episodes
                and len(in_flight) < max_in_flight
                and (attempt := next(pending, None)) is not None
            ):
                disturbed = is_disturbed_attempt(attempt, disturbed_fraction)
                args = (env_id, str(episodes_dir), seed + attempt, disturbed, keep_failed, noise)
                in_flight.add(executor.submit(_collect_attempt, *args))
            if not in_flight:
                break
            done, in_flight = wait(in_flight, return_when=FIRST_COMPLETED)
            for future in done:
                record = future.result()
                (kept if record["kept"] else failed)[record["seed"]] = record
            _write_metadata(out, settings, kept, failed, complete=False)
            if progress:
                progress(len(kept), len(failed), episodes)
    finally:
        executor.shutdown(wait=True, cancel_futures=True)
        if workers == 1:
            close_envs()

    write_dataset_stats(
        out, [_map_episode(episodes_dir / _episode_dirname(s), kept[s]["length"]) for s in sorted(kept)]
    )
    wall = time.perf_counter() - start
    metadata = _write_metadata(out, settings, kept, failed, complete=True)
    return {
        "env_id": env_id,
        "out": str(out),
        "episodes_requested": episodes,
        "kept": len(kept),
        "failed_discarded": len(failed),
        "disturbed_kept": sum(r["disturbed"] for r in kept.values()),
        "resumed_from": resumed,
        "num_steps": metadata["num_steps"],
        "mean_score_kept": float(np.mean([r["score"] for r in kept.values()])) if kept else float("nan"),
        "wall_s": wall,
        "size_on_disk_bytes": disk_usage_bytes(out),
        "shortfall": max(0, episodes - len(kept)),
    }


# ------------------------------------------------------------------------------ statistics


def compute_dataset_stats(episodes: list[TensorDict]) -> dict[str, dict[str, torch.Tensor]]:
    """Normalisation statistics over every stored frame (proprio, tactile) and every real action."""

    def rows(steps: TensorDict) -> TensorDict:
        real = ~steps["action_is_pad"]
        return TensorDict(
            {"proprio": steps["proprio"], "action": steps["action"][real], "tactile": steps["tactile"]},
            batch_size=[],
        )

    return compute_normalization(rows(steps) for steps in episodes)


def write_dataset_stats(out: Path, episodes: list[TensorDict]) -> None:
    """``out/stats.json``: :func:`compute_dataset_stats` of ``episodes``, written atomically."""
    stats = compute_dataset_stats(episodes)
    _atomic_write_json(out / STATS_FILE, {"format_version": FORMAT_VERSION, "stats": _stats_to_json(stats)})


def _stats_to_json(stats: Mapping[str, Mapping[str, torch.Tensor]]) -> dict:
    return {key: {part: value.tolist() for part, value in entry.items()} for key, entry in stats.items()}


_STATS_SHAPES = {"proprio": (17,), "action": (7,), "tactile": (6,)}


def _stats_from_json(path: Path) -> dict[str, dict[str, torch.Tensor]]:
    payload = _read_json(path, "normalisation statistics")
    if payload.get("format_version") != FORMAT_VERSION:
        raise DatasetError(f"{path} has format_version {payload.get('format_version')!r}, expected {FORMAT_VERSION}")
    stats = {}
    try:
        for key, shape in _STATS_SHAPES.items():
            stats[key] = {}
            for part in ("mean", "std"):
                value = torch.tensor(payload["stats"][key][part], dtype=torch.float32)
                if tuple(value.shape) != shape or not bool(torch.isfinite(value).all()):
                    raise DatasetError(f"{path}: stats[{key!r}][{part!r}] must be finite with shape {shape}")
                stats[key][part] = value
            if not bool((stats[key]["std"] > 0).all()):
                raise DatasetError(f"{path}: stats[{key!r}]['std'] must be positive")
    except (KeyError, TypeError, ValueError) as error:
        if isinstance(error, DatasetError):
            raise
        raise DatasetError(f"{path} is corrupted ({type(error).__name__}: {error})") from error
    return stats


# ------------------------------------------------------------------------------ the dataset


def check_start_oversampling(start_steps: int, start_share: float) -> None:
    """The rule for :meth:`DemoDataset.epoch_indices`' oversampling: ``start_share`` in [0, 1), ``start_steps`` a
    non-negative int, positive where the share is; a ``ValueError`` naming what is wrong otherwise."""
    if not isinstance(start_steps, int) or isinstance(start_steps, bool) or start_steps < 0:
        raise ValueError(f"start_steps must be a non-negative int, got {start_steps!r}")
    if not (isinstance(start_share, int | float) and 0.0 <= start_share < 1.0) or (
        start_share > 0 and start_steps == 0
    ):
        raise ValueError(f"start_share must be in [0, 1), with start_steps > 0, got {start_share!r}, {start_steps}")


class DemoDataset:
    """A collected demonstration folder, read as VT-WAM training windows.

    Args:
        path: the dataset folder written by :func:`collect_demonstrations`.
        config: window shape (``visual_offsets``, ``tactile_offsets``, ``action_horizon``) and the
            instruction tokenizer's length/vocabulary; default ``VTWAMConfig.tiny()``.
        verify_checksums: check every data file's CRC32 on load (reads the whole dataset once).
        max_episodes: read only the first ``max_episodes`` episodes (a subset for data-scaling runs);
            ``None`` reads all. Normalisation statistics stay those of the whole folder.

    Loading refuses, with a :class:`DatasetError` naming the file, a missing or corrupted metadata,
    record or statistics file, a missing, truncated or corrupted data file, a format-version mismatch,
    an unfinished collection and non-finite or out-of-range proprio / action / tactile values.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        config: VTWAMConfig | None = None,
        verify_checksums: bool = True,
        max_episodes: int | None = None,
    ) -> None:
        self.path = Path(path)
        self.config = config or VTWAMConfig.tiny()
        self.metadata = self._read_metadata()
        entries = self.metadata["episodes"]
        if max_episodes is not None:
            if not isinstance(max_episodes, int) or isinstance(max_episodes, bool) or max_episodes <= 0:
                raise ValueError(f"max_episodes must be a positive int or None, got {max_episodes!r}")
            if max_episodes > len(entries):
                raise DatasetError(f"dataset {self.path} holds {len(entries)} episodes, {max_episodes} were asked for")
            entries = entries[:max_episodes]
        self.episode_records: list[dict] = [
            _validate_episode(self.path / entry["dir"], verify_checksums) for entry in entries
        ]
        self._episodes = [self._open_episode(i) for i in range(self.num_episodes)]
        self.stats = _stats_from_json(self.path / STATS_FILE)
        self._build_index()
        self.instruction_tokens = tokenize_instruction(
            self.metadata["instruction"], self.config.instruction_length, self.config.instruction_vocab
        )

    # ------------------------------------------------------------------ loading
    def _read_metadata(self) -> dict:
        path = self.path / METADATA_FILE
        if not self.path.is_dir():
            raise DatasetError(f"dataset folder {self.path} is missing")
        metadata = _read_json(path, "dataset metadata")
        if metadata.get("format_version") != FORMAT_VERSION:
            raise DatasetError(
                f"dataset metadata {path} has format_version {metadata.get('format_version')!r}, "
                f"this library reads {FORMAT_VERSION}"
            )
        for key in ("env_id", "instruction", "episodes", "complete"):
            if key not in metadata:
                raise DatasetError(f"dataset metadata {path} is corrupted (no {key!r})")
        if not metadata["complete"]:
            raise DatasetError(f"dataset metadata {path}: the collection did not finish; rerun collect to resume it")
        if not metadata["episodes"]:
            raise DatasetError(f"dataset metadata {path} lists no episodes")
        return metadata

    def _open_episode(self, index: int) -> TensorDict:
        directory = self.path / self.metadata["episodes"][index]["dir"]
        record, entry = self.episode_records[index], self.metadata["episodes"][index]
        if (record["seed"], record["length"]) != (entry.get("seed"), entry.get("length")):
            raise DatasetError(
                f"dataset metadata {self.path / METADATA_FILE} disagrees with {directory / EPISODE_RECORD} "
                f"about seed/length: {(entry.get('seed'), entry.get('length'))} != {(record['seed'], record['length'])}"
            )
        steps = _map_episode(directory, record["length"])
        # numpy, single-threaded: torch's threaded reductions stall for milliseconds on busy cores.
        for key in ("proprio", "action", "tactile", "contact_force"):
            if not np.isfinite(steps[key].numpy()).all():
                raise DatasetError(f"{directory / EPISODE_DATA / (key + '.memmap')} holds NaN or inf")
        if not (np.abs(steps["action"].numpy()) <= 1.0).all():
            raise DatasetError(f"{directory / EPISODE_DATA / 'action.memmap'} holds actions outside [-1, 1]")
        return steps

    def _build_index(self) -> None:
        """Flat window index and in-memory copies of the small per-step arrays."""
        lengths = torch.tensor([r["length"] for r in self.episode_records], dtype=torch.long)
        self.episode_lengths = lengths  # actions per episode, T_e
        self._frame_start = torch.cumsum(torch.cat([torch.zeros(1, dtype=torch.long), lengths[:-1] + 1]), 0)
        self._window_episode = torch.repeat_interleave(torch.arange(len(lengths)), lengths)
        self._window_step = torch.cat([torch.arange(int(n)) for n in lengths])
        # proprio, action and contact are small: keep them in memory, concatenated over episodes.
        self._small = {
            key: torch.cat([steps[key] for steps in self._episodes]) for key in ("proprio", "action", "contact")
        }
        self._row_views = {
            key: [_row_words(steps[key]) for steps in self._episodes] for key in ("wrist_rgb", "tactile")
        }
        self._unforeseen_from, self._unforeseen_until = self._unforeseen_labels()
        self._visual_offsets = torch.tensor((0, *self.config.visual_offsets))
        self._tactile_offsets = torch.tensor((0, *self.config.tactile_offsets))
        self._action_offsets = torch.arange(self.config.action_horizon)

    def _unforeseen_labels(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Per episode (E,) each: labels from step ``from`` on are unforeseeable for windows anchored before
        step ``until``.

        In an approach-bump collection (:class:`ActionNoise`) the shove of steps ``[first, end)`` is drawn
        at random, so a window anchored before it ends cannot see it coming, and its labels from the shove on
        (the expert's reaction to being pushed, then its way back) are noise to it: they taught the policy to
        wander sideways in a random direction. Those labels are masked (``action_is_pad``); the windows
        anchored after the shove see the tool beside its target and keep their whole chunk, which is the
        correction the collection exists for. Episodes without a shove mask nothing (``until`` 0)."""
        noise = ActionNoise.of_collection(self.metadata.get("collection", {}))
        if not noise.bump_mm:
            none = torch.zeros(self.num_episodes, dtype=torch.long)
            return none, none
        first, end = zip(*(noise.bump_steps(record["seed"]) for record in self.episode_records), strict=True)
        return torch.tensor(first, dtype=torch.long), torch.tensor(end, dtype=torch.long)

    # ------------------------------------------------------------------ access
    @property
    def num_episodes(self) -> int:
        return len(self.episode_records)

    @property
    def num_windows(self) -> int:
        """Number of training windows: one per stored action step."""
        return len(self._window_episode)

    def episode(self, index: int) -> TensorDict:
        """Episode ``index`` as a memory-mapped TensorDict of batch size [T + 1] (module docstring)."""
        if not -self.num_episodes <= index < self.num_episodes:
            raise IndexError(f"episode index {index} out of range for {self.num_episodes} episodes")
        return self._episodes[index]

    def window_index(self) -> torch.Tensor:
        """LongTensor (num_windows, 2): ``(episode, start step t)`` of every window id, in id order."""
        return torch.stack([self._window_episode, self._window_step], dim=1)

    def epoch_indices(
        self,
        epoch: int,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        start_steps: int = 0,
        start_share: float = 0.0,
    ) -> torch.Tensor:
        """This rank's window ids for one epoch: one permutation of all ids from ``(seed, epoch)``, shared
        by every rank, split into ``world_size`` interleaved shares of equal length (the last
        ``num_windows % world_size`` ids are dropped) so that DDP ranks step together.

        ``start_share`` > 0 oversamples the windows that start in the first ``start_steps`` steps of their
        episode (where an insertion expert moves to what it saw) until they are that share of the epoch: every
        window still comes once, the start windows again and again (cycling through them in a shuffled order),
        and the epoch grows by those repeats."""
        if not 0 <= rank < world_size:
            raise ValueError(f"rank must be in [0, world_size={world_size}), got {rank}")
        check_start_oversampling(start_steps, start_share)
        generator = torch.Generator().manual_seed(int(seed) * 1_000_003 + int(epoch))
        ids = torch.arange(self.num_windows)
        starts = torch.nonzero(self._window_step < start_steps).flatten() if start_share > 0 else ids[:0]
        extra = (start_share * self.num_windows - len(starts)) / (1.0 - start_share)
        if len(starts) and extra > 0:
            cycles = math.ceil(extra / len(starts))
            repeats = torch.cat([starts[torch.randperm(len(starts), generator=generator)] for _ in range(cycles)])
            ids = torch.cat([ids, repeats[: round(extra)]])
        permutation = ids[torch.randperm(len(ids), generator=generator)]
        usable = len(permutation) - len(permutation) % world_size
        return permutation[rank:usable:world_size]

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> TensorDict:
        """``batch_size`` windows drawn uniformly (with replacement) over all windows."""
        if batch_size <= 0:
            raise ValueError(f"batch_size must be positive, got {batch_size}")
        return self.windows(torch.randint(self.num_windows, (batch_size,), generator=generator))

    def fingerprint(self) -> str:
        """SHA-256 over what the stored frames are: the env, every episode's seed, length and data-file
        checksums (the frames' order included). Two datasets share it only if they hold the same frames."""
        episodes = [
            (record["seed"], record["length"], sorted(record.get("files", {}).items()))
            for record in self.episode_records
        ]
        text = json.dumps([self.metadata["env_id"], episodes], sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()

    @property
    def num_frames(self) -> int:
        """Stored frames over all episodes (``T_e + 1`` per episode): the rows of a
        :class:`~vtwam_policy.latents.FrameLatents` table of this dataset."""
        return int((self.episode_lengths + 1).sum())

    def windows(self, window_ids: torch.Tensor, latents: FrameLatents | None = None) -> TensorDict:
        """Training windows for the given window ids (B,), in the data contract of ``VTWAM.loss``:
        ``wrist_rgb`` uint8 (B, 1+F, 128, 128, 3), ``tactile`` float32 (B, 1+Tf, 6, 35, 20) mm,
        ``proprio`` (B, 17), ``action`` (B, S_a, 7), the ``*_is_pad`` masks, ``contact`` (B, S_a) and
        ``instruction_tokens`` (B, L).

        With ``latents`` (this dataset's frames encoded once, :func:`~vtwam_policy.latents.encode_dataset_frames`)
        the frames are replaced by their tokens: ``visual_tokens`` (B, (1+F)·P_v, D_v) and, if the
        table has touch, ``tactile_tokens`` (B, (1+Tf)·P_t, D_t), frame-major as ``VTWAM.encode_*`` give them."""
        window_ids = torch.as_tensor(window_ids, dtype=torch.long)
        if window_ids.ndim != 1 or (
            window_ids.numel() and not (0 <= window_ids.min() and window_ids.max() < self.num_windows)
        ):
            raise ValueError(f"window ids must be a 1-D tensor in [0, {self.num_windows})")
        episodes, steps = self._window_episode[window_ids], self._window_step[window_ids]
        lengths = self.episode_lengths[episodes][:, None]
        frame_start = self._frame_start[episodes][:, None]
        # Frames run to the final observation (row T); actions to the last real action (row T - 1).
        visual_rows = steps[:, None] + self._visual_offsets
        tactile_rows = steps[:, None] + self._tactile_offsets
        action_rows = steps[:, None] + self._action_offsets
        unforeseen = (steps < self._unforeseen_until[episodes])[:, None] & (
            action_rows >= self._unforeseen_from[episodes][:, None]
        )
        action_is_pad = (action_rows >= lengths) | unforeseen
        action_index = frame_start + torch.minimum(action_rows, lengths - 1)
        batch_size = len(window_ids)
        visual_frames, tactile_frames = torch.minimum(visual_rows, lengths), torch.minimum(tactile_rows, lengths)
        if latents is None:
            frames = {
                "wrist_rgb": self._gather("wrist_rgb", episodes, visual_frames),
                "tactile": self._gather("tactile", episodes, tactile_frames),
            }
        else:
            frames = self._gather_tokens(latents, frame_start + visual_frames, frame_start + tactile_frames)
        return TensorDict(
            {
                **frames,
                "proprio": self._small["proprio"][frame_start[:, 0] + steps],
                "action": self._small["action"][action_index],
                "action_is_pad": action_is_pad,
                "wrist_rgb_is_pad": visual_rows > lengths,
                "tactile_is_pad": tactile_rows > lengths,
                "contact": self._small["contact"][action_index] & ~action_is_pad,
                "instruction_tokens": self.instruction_tokens.expand(batch_size, -1).clone(),
            },
            batch_size=[batch_size],
        )

    def _gather_tokens(
        self, latents: FrameLatents, visual_frames: torch.Tensor, tactile_frames: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """Tokens of global frame indices (B, K) -> {"visual_tokens", "tactile_tokens"} (B, K·P, D)."""
        if latents.dataset != self.fingerprint():
            raise ValueError(
                f"the latent table was encoded from another dataset ({latents.num_frames} frames, "
                f"fingerprint {latents.dataset[:12]}) than {self.path} ({self.num_frames} frames, "
                f"fingerprint {self.fingerprint()[:12]})"
            )
        tokens = {"visual_tokens": latents.visual[visual_frames].flatten(1, 2)}
        if latents.tactile is not None:
            tokens["tactile_tokens"] = latents.tactile[tactile_frames].flatten(1, 2)
        return tokens

    def _gather(self, key: str, episodes: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """Rows (B, K) of episode-local frame indices -> (B, K, *frame) from the per-episode memmaps.

        One numpy fancy-index read per distinct episode in the batch, on rows viewed as wide words (a
        128×128×3 uint8 frame is 6144 int64 words, ~8× faster to move than 49152 bytes).  numpy, not
        torch: torch's multi-threaded index kernels stall for milliseconds per call when the cores are
        busy with other work (training, rollouts), while these copies are memory-bound anyway."""
        batch, frames = rows.shape
        row_shape, dtype = EPISODE_KEYS[key]
        views = self._row_views[key]
        output = np.empty((batch, frames, views[0].shape[1]), dtype=views[0].dtype)
        episodes_np, rows_np = episodes.numpy(), rows.numpy()
        order = np.argsort(episodes_np, kind="stable")
        distinct, starts = np.unique(episodes_np[order], return_index=True)
        for episode, members in zip(distinct.tolist(), np.split(order, starts[1:]), strict=True):
            output[members] = views[episode][rows_np[members]]
        return torch.from_numpy(output).view(dtype).reshape(batch, frames, *row_shape)

    def __repr__(self) -> str:
        return (
            f"DemoDataset({str(self.path)!r}, env_id={self.metadata['env_id']!r}, episodes={self.num_episodes}, "
            f"windows={self.num_windows})"
        )

"""Imitation training (vtwam_policy.train), evaluation (vtwam_policy.evaluation, rollout) and the bc CLI.

The default tests train a few steps on a real one-episode WipeVase dataset (collected once per session).
``-m slow``: the ``finetune/bc.py --quick`` run end to end, and a real SIGKILL + ``--resume``.
"""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from vtwam_policy.data import DatasetError
from vtwam_policy.evaluation import EVAL_KEYS, EVAL_SEED_BASE, evaluate_policy, read_eval, write_eval
from vtwam_policy.model import VTWAM
from vtwam_policy.rollout import ChunkExecutor
from vtwam_policy.train import (
    TrainConfig,
    WindowSampler,
    latest_checkpoint,
    read_metrics,
    resolve_checkpoint,
    train,
    warmup_cosine,
)
from vtwam_policy.video import read_video

REPO = Path(__file__).resolve().parents[1]


def tiny_config(data: Path, **overrides) -> TrainConfig:
    values = dict(
        data=str(data),
        steps=4,
        batch_size=4,
        tactile_vae_steps=3,
        visual_vae_steps=3,
        tokenizer_windows=16,
        checkpoint_every=2,
        progress=False,
    )
    return TrainConfig(**(values | overrides))


@pytest.fixture(scope="session")
def one_episode_dataset(tmp_path_factory) -> Path:
    from vtwam_policy.data import collect_demonstrations

    path = tmp_path_factory.mktemp("bc_data") / "WipeVase-1"
    collect_demonstrations("WipeVase", 1, path, disturbed_fraction=0.0, workers=1)
    return path


@pytest.fixture(scope="session")
def dataset(one_episode_dataset):
    from vtwam_policy.config import VTWAMConfig
    from vtwam_policy.data import DemoDataset

    return DemoDataset(one_episode_dataset, VTWAMConfig.tiny())


class _Crash(RuntimeError):
    pass


def test_warmup_cosine_schedule():
    total, warmup = 200, 10  # 5 % warmup
    factors = [warmup_cosine(step, total, 0.05) for step in range(total)]
    assert factors[0] == pytest.approx(1 / warmup)
    assert factors[warmup - 1] == pytest.approx(1.0)
    assert all(a < b for a, b in zip(factors[:warmup], factors[1:warmup], strict=False))
    after = factors[warmup:]
    assert all(a >= b for a, b in zip(after, after[1:], strict=False))
    assert factors[warmup + (total - warmup) // 2] == pytest.approx(0.5, abs=0.01)  # cosine midpoint
    assert warmup_cosine(total, total, 0.05) == pytest.approx(0.0)


def test_window_sampler_is_resumable_and_splits_ranks(dataset):
    sampler = WindowSampler(dataset, batch_size=7, seed=3)
    for _ in range(5):
        sampler.next_ids()
    state = sampler.state_dict()
    expected = [sampler.next_ids() for _ in range(40)]  # crosses several epochs
    restored = WindowSampler(dataset, batch_size=7, seed=3)
    restored.load_state_dict(state)
    assert all(torch.equal(a, b) for a, b in zip(expected, [restored.next_ids() for _ in range(40)], strict=True))
    # one epoch of two ranks: disjoint shares that cover every window but the odd one out
    ranks = [WindowSampler(dataset, batch_size=1, seed=0, rank=r, world_size=2) for r in range(2)]
    share = dataset.num_windows // 2
    ids = [torch.cat([s.next_ids() for _ in range(share)]) for s in ranks]
    assert len(set(ids[0].tolist()) | set(ids[1].tolist())) == 2 * share
    assert not set(ids[0].tolist()) & set(ids[1].tolist())


@pytest.fixture
def one_intra_op_thread():
    """Bitwise comparisons need one intra-op thread: with several, some CPU kernels reduce in an order that
    varies from run to run, so two identical fresh runs already differ in the last bits (seen in CI)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_training_writes_run_and_resume_continues_exactly(dataset, tmp_path, one_intra_op_thread):
    """An uninterrupted 4-step run against one that crashes after step 3 (last checkpoint: step 2)
    and resumes: the resumed run recomputes steps 3 and 4 with bitwise the same losses and weights."""
    config = tiny_config(dataset.path)
    full = train(config, tmp_path / "full", dataset=dataset)
    full_rows = read_metrics(tmp_path / "full")
    assert [row["step"] for row in full_rows] == [1, 2, 3, 4]
    assert all(np.isfinite(row["loss"]) and row["loss"] > 0 for row in full_rows)
    assert full_rows[0]["lr"] == pytest.approx(1e-4)  # one warmup step (5 % of 4 rounds up to 1)
    run = tmp_path / "full"
    for name in ("config.json", "metrics.jsonl", "tokenizers.json", "loss_curve.png"):
        assert (run / name).is_file(), name
    assert latest_checkpoint(run).name == "step_0000004"
    assert sorted(p.name for p in (run / "checkpoints").glob("step_*")) == ["step_0000002", "step_0000004"]
    tokenizers = json.loads((run / "tokenizers.json").read_text())
    assert set(tokenizers) >= {"visual_vae", "tactile_vae"}

    def crash_after_step_3(step: int, row: dict) -> None:
        if step == 3:
            raise _Crash("simulated kill")

    with pytest.raises(_Crash):
        train(config, tmp_path / "crashed", dataset=dataset, on_step=crash_after_step_3)
    assert latest_checkpoint(tmp_path / "crashed").name == "step_0000002"
    resumed = train(config, tmp_path / "crashed", dataset=dataset, resume=True)
    assert resumed["resumed_from_step"] == 2
    rows = read_metrics(tmp_path / "crashed")
    assert [row["step"] for row in rows] == [1, 2, 3, 4]  # the crashed run's step-3 row was replaced
    for mine, reference in zip(rows, full_rows, strict=True):
        assert mine["loss"] == reference["loss"], mine["step"]
    for name, value in full["model"].state_dict().items():
        assert torch.equal(value, resumed["model"].state_dict()[name]), name


def test_weight_average_follows_its_recursion_and_swaps_back():
    from vtwam_policy.train import WeightAverage

    parameter = torch.nn.Parameter(torch.zeros(3))
    average = WeightAverage([parameter], decay=0.9)
    expected = torch.zeros(3)
    for step, value in enumerate((1.0, 2.0, 4.0, 4.0), start=1):
        parameter.data.fill_(value)
        average.update(step)
        weight = 1 - min(0.9, (1 + step) / (10 + step))  # the warm-up: 0.82, 0.75, 0.69, 0.64
        expected += weight * (value - expected)
        torch.testing.assert_close(average.average[0], expected)
    with average.swapped_in():
        torch.testing.assert_close(parameter.data, expected)
    assert torch.equal(parameter.data, torch.full((3,), 4.0))
    with pytest.raises(ValueError, match="2 tensors for 1 parameters"):
        average.load_state_dict([torch.zeros(3)] * 2)


def test_weight_average_is_checkpointed_loadable_and_resumed_exactly(dataset, tmp_path, one_intra_op_thread):
    """With ema_decay every checkpoint holds the averaged weights as a model of its own (ema/), and a run killed
    after step 3 resumes to bitwise the same average as the uninterrupted run."""
    from vtwam_policy.model import VTWAM
    from vtwam_policy.train import resolve_checkpoint

    config = tiny_config(dataset.path, ema_decay=0.5)
    full = train(config, tmp_path / "full", dataset=dataset)
    averaged = VTWAM.load(resolve_checkpoint(full["checkpoint_ema"]))
    raw = full["model"].state_dict()
    changed = [n for n, v in averaged.state_dict().items() if not torch.equal(v, raw[n])]
    assert changed and all("vae" not in name for name in changed)  # the frozen tokenizers are not averaged

    def crash_after_step_3(step: int, row: dict) -> None:
        if step == 3:
            raise _Crash("simulated kill")

    with pytest.raises(_Crash):
        train(config, tmp_path / "crashed", dataset=dataset, on_step=crash_after_step_3)
    resumed = train(config, tmp_path / "crashed", dataset=dataset, resume=True)
    again = VTWAM.load(resumed["checkpoint_ema"])
    for name, value in averaged.state_dict().items():
        assert torch.equal(value, again.state_dict()[name]), name
    assert train(tiny_config(dataset.path, steps=1), tmp_path / "plain", dataset=dataset)["checkpoint_ema"] is None


def test_training_refuses_bad_input(dataset, tmp_path):
    with pytest.raises(ValueError, match="steps"):
        tiny_config(dataset.path, steps=0).validate()
    with pytest.raises(ValueError, match="unknown variant"):
        tiny_config(dataset.path, variant="vtwam2").validate()
    with pytest.raises(ValueError, match="no checkpoint|not a training run"):
        train(tiny_config(dataset.path), tmp_path / "empty", dataset=dataset, resume=True)
    config = tiny_config(dataset.path, steps=2)
    train(config, tmp_path / "run", dataset=dataset)
    with pytest.raises(ValueError, match="already holds a training run"):
        train(config, tmp_path / "run", dataset=dataset)
    with pytest.raises(ValueError, match="steps"):
        train(tiny_config(dataset.path, steps=3), tmp_path / "run", dataset=dataset, resume=True)
    with pytest.raises(ValueError, match="does not exist"):
        resolve_checkpoint(tmp_path / "missing")


def test_precision_is_checked_and_old_runs_read_as_they_ran(dataset):
    with pytest.raises(ValueError, match="precision must be one of"):
        tiny_config(dataset.path, precision="fp16").validate()
    with pytest.raises(ValueError, match="ema_decay must be in"):
        tiny_config(dataset.path, ema_decay=1.0).validate()
    saved = tiny_config(dataset.path).to_dict()
    del saved["precision"]  # a run folder written before the field: bf16 autocast ran on CUDA only
    assert TrainConfig.from_dict(saved).precision == "fp32"
    assert TrainConfig.from_dict(saved | {"device": "cuda"}).precision == "bf16"
    assert TrainConfig().precision == "bf16"  # the paper's mixed precision


def test_native_bf16_is_read_from_the_cpu_flags(tmp_path):
    from vtwam_policy.train import cpu_has_native_bf16

    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor : 0\nflags : fpu sse2 avx2 avx512f avx512bw\n")
    assert cpu_has_native_bf16(cpuinfo) is False
    cpuinfo.write_text("processor : 0\nflags : fpu avx512f avx512_bf16\n")
    assert cpu_has_native_bf16(cpuinfo) is True
    assert cpu_has_native_bf16(tmp_path / "missing") is None


def _bc_cli():
    """finetune/bc.py as a module (it is a script, not part of the package)."""
    spec = importlib.util.spec_from_file_location("bc_cli", REPO / "finetune" / "bc.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_demos_flag_picks_the_training_subset(one_episode_dataset, tmp_path):
    bc = _bc_cli()
    assert bc.resolve_config(bc.parse_args([]))[0].demos is None  # every episode of the folder
    assert bc.resolve_config(bc.parse_args(["--quick"]))[0].demos == 5
    config, _ = bc.resolve_config(bc.parse_args(["--demos", "1", "--data", str(one_episode_dataset)]))
    assert config.demos == 1
    bc.ensure_dataset(config, is_main=True)  # the folder already holds it: nothing is collected
    config.demos = None
    bc.ensure_dataset(config, is_main=True)
    assert json.loads((one_episode_dataset / "dataset.json").read_text())["num_episodes"] == 1
    config.demos = 1
    config.steps, config.tactile_vae_steps, config.visual_vae_steps, config.tokenizer_windows = 1, 1, 1, 4
    config.batch_size, config.progress = 2, False
    train(config, tmp_path / "run")  # loads the first episode of the folder
    assert json.loads((tmp_path / "run" / "config.json").read_text())["train"]["demos"] == 1
    resumed = bc.resolve_config(bc.parse_args(["--resume", str(tmp_path / "run"), "--demos", "2"]))[0]
    with pytest.raises(ValueError, match="demos"):
        train(resumed, tmp_path / "run", resume=True)  # a different training set is not a resume
    too_many = tiny_config(one_episode_dataset, demos=2)
    with pytest.raises(DatasetError, match="holds 1 episodes, 2 were asked for"):
        train(too_many, tmp_path / "too_many")


def _ddp_worker(rank: int, world_size: int, port: int, data: str, out: str) -> None:
    os.environ.update(
        MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world_size), LOCAL_RANK=str(rank)
    )
    torch.set_num_threads(1)
    summary = train(tiny_config(Path(data), steps=3, checkpoint_every=3), Path(out) / "run")
    torch.save(summary["model"].state_dict(), Path(out) / f"rank{rank}.pt")
    torch.distributed.destroy_process_group()


def test_two_process_ddp_keeps_identical_weights(one_episode_dataset, tmp_path):
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    torch.multiprocessing.spawn(_ddp_worker, args=(2, port, str(one_episode_dataset), str(tmp_path)), nprocs=2)
    states = [torch.load(tmp_path / f"rank{r}.pt") for r in range(2)]
    initial = VTWAM.load(tmp_path / "run" / "checkpoints" / "step_0000000").state_dict()
    changed = 0
    for name, value in states[0].items():
        assert torch.equal(value, states[1][name]), name  # bitwise identical on both ranks
        changed += not torch.equal(value, initial[name])
    assert changed > 10  # and the training did move the weights
    assert json.loads((tmp_path / "run" / "config.json").read_text())["world_size"] == 2
    assert [row["step"] for row in read_metrics(tmp_path / "run")] == [1, 2, 3]


def test_chunk_executor_and_evaluation(dataset, tmp_path):
    train(tiny_config(dataset.path, steps=2), tmp_path / "run", dataset=dataset)
    model = VTWAM.load(resolve_checkpoint(tmp_path / "run"))
    executor = ChunkExecutor(model, execute_steps=8)
    episode = dataset.episode(0)
    observation = {key: episode[key][0].numpy() for key in ("wrist_rgb", "tactile", "proprio")}
    runs = []
    for _ in range(2):
        executor.reset(seed=5)
        runs.append(np.stack([executor(observation) for _ in range(10)]))
    assert runs[0].shape == (10, 7) and runs[0].dtype == np.float32
    assert np.array_equal(runs[0], runs[1])  # same seed -> the same actions
    assert executor.replans == 2 and np.abs(runs[0]).max() <= 1.0
    with pytest.raises(ValueError, match="execute_steps"):
        ChunkExecutor(model, execute_steps=17)

    video = tmp_path / "trial.mp4"
    result = evaluate_policy(model, "WipeVase", trials=1, video_path=video, max_episode_steps=12, progress=False)
    assert set(EVAL_KEYS) <= set(result)
    assert result["seeds"] == [EVAL_SEED_BASE] and result["scores"][0] in (0.0, 0.5, 1.0)
    assert result["per_trial"][0]["steps"] == 12 and result["per_trial"][0]["replans"] == 2
    frames = read_video(video)
    assert frames.shape[0] == 1 + 12 and frames.shape[2] > 320  # every step; the scene plus the tactile panels
    assert "closest_lateral_error" not in result["per_trial"][0]  # a wiping task has no insertion measures
    # An insertion trial keeps how close it came: the smallest lateral error it reached, and the deepest tip.
    plug = evaluate_policy(model, "InsertPlug", trials=1, max_episode_steps=6, progress=False)["per_trial"][0]
    assert 0.0 <= plug["closest_lateral_error"] < 0.1 and plug["deepest_insertion"] < 0.0  # still above the face
    path = write_eval(tmp_path / "eval.json", result)
    assert read_eval(path)["mean_score"] == result["mean_score"]
    with pytest.raises(ValueError, match="lacks"):
        write_eval(tmp_path / "bad.json", {"task": "WipeVase"})


@pytest.mark.slow
def test_bc_quick_end_to_end(tmp_path):
    """The README's smoke command: 5 demos, 50 steps, 2 trials, into a temporary folder."""
    run = tmp_path / "run"
    command = [
        sys.executable,
        str(REPO / "finetune" / "bc.py"),
        "--quick",
        "--out",
        str(run),
        "--data",
        str(tmp_path / "data"),
        "--no-progress",
    ]
    completed = subprocess.run(command, capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert completed.returncode == 0, completed.stderr[-3000:]
    result = read_eval(run / "eval.json")
    assert result["trials"] == 2 and result["variant"] == "vtwam" and result["task"] == "WipeVase"
    assert len(read_metrics(run)) == 50
    assert (run / "eval_video.mp4").is_file() and (run / "loss_curve.png").is_file()
    assert "mean score" in completed.stdout


@pytest.mark.slow
def test_bc_sigkill_then_resume(one_episode_dataset, tmp_path):
    """A real kill -9 mid-run, then --resume: training continues at the step after the last checkpoint."""
    run = tmp_path / "run"
    base = [sys.executable, str(REPO / "finetune" / "bc.py")]
    flags = [
        "--data",
        str(one_episode_dataset),
        "--steps",
        "400",
        "--batch-size",
        "2",
        "--eval-trials",
        "0",
        "--tokenizer-steps",
        "2",
        "--no-progress",
    ]
    process = subprocess.Popen(
        base + flags + ["--out", str(run)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    try:
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline and not (run / "checkpoints" / "step_0000250").is_dir():
            time.sleep(0.5)
        assert (run / "checkpoints" / "step_0000250").is_dir(), "no step-250 checkpoint appeared"
    finally:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()
    assert latest_checkpoint(run).name == "step_0000250"
    completed = subprocess.run(
        base + ["--resume", str(run), "--eval-trials", "0", "--no-progress"],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert completed.returncode == 0, completed.stderr[-3000:]
    assert [row["step"] for row in read_metrics(run)] == list(range(1, 401))
    assert latest_checkpoint(run).name == "step_0000400"

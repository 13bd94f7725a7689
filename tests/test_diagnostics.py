"""Contact-force profiles (vtwam_policy.diagnostics): steps land in the right force bands with their actions, and
the expert's own rollout and its demonstrations spend their contact in the task's band."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from column_encoder import ColumnEncoder  # tests/column_encoder.py

import vtwam_gym
from vtwam_policy import VTWAM, VTWAMConfig
from vtwam_policy.data import DemoDataset, collect_demonstrations
from vtwam_policy.diagnostics import (
    FORCE_EDGES,
    action_loss_by_phase,
    anchor_linear_probe,
    dataset_force_profile,
    first_chunk_localisation,
    force_profile,
    summarise_force_steps,
    tactile_load_fidelity,
)


def test_steps_are_binned_by_force_with_their_mean_action():
    forces = np.array([0.0, 0.05, 5.0, 5.0, 50.0])
    dz = np.array([-1.0, -0.5, 0.2, 0.4, -0.9])
    bins = summarise_force_steps(forces, dz, leads_mm=np.array([0, 0, -1, -3, -20]))
    assert list(bins) == [f"[{lo:g}, {hi:g}) N" for lo, hi in zip(FORCE_EDGES[:-1], FORCE_EDGES[1:], strict=True)]
    assert sum(entry["steps"] for entry in bins.values()) == 5
    assert bins["[0, 0.1) N"]["mean_dz_action"] == pytest.approx(-0.75)
    assert bins["[2, 9) N"] == {"steps": 2, "share": 0.4, "mean_dz_action": pytest.approx(0.3), "mean_z_lead_mm": -2.0}
    assert bins["[40, inf) N"]["steps"] == 1 and "mean_dz_action" not in bins["[9, 20) N"]
    with pytest.raises(ValueError, match="same shape"):
        summarise_force_steps(forces, dz[:-1])


def test_the_expert_and_its_demonstrations_press_inside_the_wiping_band(tmp_path):
    env = gym.make("VTWAM/WipeBoard-v0", camera=False)
    profile = force_profile(env, vtwam_gym.make_expert(env), seeds=[0])
    env.close()
    assert profile["scores"] == [1.0] and sum(entry["share"] for entry in profile["bins"].values()) == pytest.approx(1)
    assert profile["bins"]["[2, 9) N"]["share"] > 0.5  # the WipeBoard band is 2-9 N
    assert profile["bins"]["[40, inf) N"]["steps"] == 0
    collect_demonstrations("WipeBoard", 1, tmp_path / "demos", disturbed_fraction=0.0, workers=1)
    dataset = DemoDataset(tmp_path / "demos")
    demos = dataset_force_profile(dataset)
    assert demos["bins"]["[2, 9) N"]["share"] > 0.5
    # The stored touch carries the eraser's load: the experts' axial load tracks the true contact force.
    model = VTWAM(VTWAMConfig.tiny())
    model.set_normalization(dataset.stats)
    fidelity = tactile_load_fidelity(model, dataset)
    assert fidelity["frames"] == dataset.num_frames and fidelity["correlation_with_force"]["original"] > 0.95
    assert -1 <= fidelity["correlation_with_force"]["reconstructed"] <= 1  # (an untrained tokenizer here)
    with pytest.raises(ValueError, match="no tactile tokenizer"):
        tactile_load_fidelity(VTWAM(VTWAMConfig.tiny("fastwam")), dataset)


class _ImageDataset:
    """Episodes whose first expert actions move toward a bright column of the wrist image (x) and a fixed y."""

    metadata = {"instruction": "insert the plug"}
    num_episodes = 20

    def episode(self, index: int) -> dict:
        column = 8 + 5 * index
        image = torch.zeros(1, 128, 128, 3, dtype=torch.uint8)
        image[0, :, column : column + 4] = 255
        action = torch.zeros(16, 7)
        action[:, 0] = (column - 64) / 64  # toward the bright column, in action units
        action[:, 1] = 0.3
        return {
            "wrist_rgb": image,
            "tactile": torch.zeros(1, 6, 35, 20),
            "proprio": torch.zeros(1, 17),
            "action": action,
        }


class _ColumnReadingPolicy:
    """A stand-in policy that finds the bright column in its image and moves toward it, with y fixed."""

    config = VTWAMConfig.tiny()

    def predict_action_chunk(self, observation, generator=None):
        image = observation["wrist_rgb"][0].float().mean(dim=(0, 2))
        column = float(image.argmax()) - 64
        action = torch.zeros(1, 16, 7)
        action[..., 0], action[..., 1] = column / 64, 0.3
        return {"action": action}


def test_first_chunk_localisation_tells_a_policy_that_reads_the_image():
    report = first_chunk_localisation(_ColumnReadingPolicy(), _ImageDataset(), episodes=10)
    assert report["x"]["correlation"] > 0.99 and report["x"]["policy_std_mm"] > 20  # it follows the image...
    assert report["x"]["correlation_swapped_image"] < 0.5  # ...and another episode's image leads it elsewhere
    assert report["y"]["demonstration_std_mm"] == 0 and report["y"]["correlation"] is None  # nothing to follow
    assert report["median_error_mm"] < 10


class _NoisyYDataset(_ImageDataset):
    """As :class:`_ImageDataset`, but y moves by a per-episode amount the image says nothing about."""

    def episode(self, index: int) -> dict:
        episode = super().episode(index)
        episode["action"][:, 1] = float(torch.randn((), generator=torch.Generator().manual_seed(index))) * 0.2
        return episode


def test_anchor_linear_probe_reads_what_the_image_holds_and_not_what_it_does_not():
    report = anchor_linear_probe(ColumnEncoder(sigma_px=4), _NoisyYDataset(), steps=(0,))
    assert report["frames"] == 20
    assert report["x"]["r2"] > 0.9 and report["x"]["r2_first_frames"] == report["x"]["r2"]  # one frame each
    assert report["y"]["target_std_mm"] > 5 and report["y"]["r2"] < 0.3  # held-out episodes: nothing to read


class _StepDataset:
    """Three episodes of 50 windows; a window 'is' its start step."""

    steps = torch.arange(50).repeat(3)

    def window_index(self) -> torch.Tensor:
        return torch.stack([torch.arange(150) // 50, self.steps], dim=1)

    def windows(self, ids: torch.Tensor) -> torch.Tensor:
        return self.steps[ids]


class _StepLossModel:
    """loss_a of a batch = the mean start step of its windows."""

    def loss(self, batch: torch.Tensor, generator=None) -> dict:
        return {"loss_a": batch.float().mean()}


def test_action_loss_by_phase_splits_the_windows_at_the_episodes_first_steps():
    report = action_loss_by_phase(_StepLossModel(), _StepDataset(), first_steps=8, windows=100)
    assert report["start"]["windows"] == 24 and report["rest"]["windows"] == 100  # 3 x 8; capped at 100 of 126
    assert report["start"]["loss_a"] == pytest.approx(3.5)  # mean of 0..7, batches weighted by their size
    assert 8 <= report["rest"]["loss_a"] <= 49


def test_insertion_approach_trace_tells_an_expert_from_a_policy_that_stays_put():
    from vtwam_policy.diagnostics import insertion_approach_trace

    env = gym.make("VTWAM/InsertPlug-v0", camera=False, hold_tool=True)
    expert = insertion_approach_trace(env, vtwam_gym.make_expert(env), [200000, 200001], steps=60)
    still = insertion_approach_trace(env, lambda observation: np.zeros(6, np.float32), [200000, 200001], steps=60)
    env.close()
    # The expert moves over the planned hole first (to its raster's first corner, within 3 + 1.5 mm per axis of
    # the plan), then comes down there.
    assert expert["median_offset_mm"]["0"] > 20.0 and expert["median_offset_mm"]["32"] < 7.0
    assert expert["reached_near_face"] == 2 and expert["median_offset_near_face_mm"] < 7.0
    # A policy that commands nothing stays where it started, never comes down, and moves 0 mm sideways.
    assert still["median_offset_mm"]["32"] == pytest.approx(still["median_offset_mm"]["0"], abs=1.0)
    assert still["reached_near_face"] == 0 and still["median_sideways_after_first_chunk_mm"] == 0.0


def test_experiment_record_gathers_losses_validation_and_approach_from_a_run(tmp_path):
    import importlib.util
    import json
    from pathlib import Path

    from vtwam_policy.evaluation import write_eval

    script = Path(__file__).resolve().parents[1] / "scripts" / "experiment_record.py"
    spec = importlib.util.spec_from_file_location("experiment_record", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"train": {"task": "InsertPlug", "steps": 40}}))
    rows = [{"step": s, "loss": 2.0 - s / 40, "loss_a": 1.0 - s / 40} for s in range(1, 41)]
    (run / "metrics.jsonl").write_text("".join(json.dumps(row) + "\n" for row in rows))
    trials = [{"seed": 200000 + i, "score": float(i == 0), "closest_lateral_error": e, "tool_dropped": i == 2}
              for i, e in enumerate([0.001, 0.010, 0.020, 0.002])]
    write_eval(run / "eval_validation.json", {"task": "InsertPlug", "variant": "vtwam", "mode": "visual_cache",
                                              "trials": 4, "seeds": [t["seed"] for t in trials],
                                              "scores": [t["score"] for t in trials], "mean_score": 0.25,
                                              "disturbance": False, "checkpoint": "x", "per_trial": trials})
    out = module.main(["--run", str(run), "--name", "demo", "--experiment", "e", "--command", "c",
                       "--out-dir", str(tmp_path / "out")])
    payload = json.loads(out.read_text())
    assert payload["final_losses"]["steps"] == 40 and payload["final_losses"]["loss_a"] == pytest.approx(0.0125)
    validation = payload["validation"]
    assert validation["mean_score"] == 0.25 and validation["trials_within_3_mm"] == 2
    assert validation["closest_lateral_error_median_mm"] == pytest.approx(6.0) and validation["tool_dropped"] == 1
    assert "diagnose" not in payload  # no diagnose.json in the run
    (run / "metrics.jsonl").write_text("")
    with pytest.raises(SystemExit, match="no training steps"):
        module.main(["--run", str(run), "--name", "demo", "--experiment", "e", "--command", "c",
                     "--out-dir", str(tmp_path / "out")])

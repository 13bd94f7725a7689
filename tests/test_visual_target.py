"""The visual-target input of the residual: seat-offset labels, the probe's fit, its file, and the observation.

A stand-in tokenizer (the image's column profile) and a synthetic dataset check that the probe reads what the
image holds and not what it does not; the real tiny VT-WAM checks the observation wrapper and that the residual
actor actually reads the new input.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from column_encoder import ColumnEncoder  # tests/column_encoder.py

from vtwam_policy.actor import make_residual_actor, residual_input_keys
from vtwam_policy.config import VTWAMConfig
from vtwam_policy.model import VTWAM
from vtwam_policy.residual import ResidualConfig, config_env, observation_dims
from vtwam_policy.visual_target import (
    OBS_KEY,
    PROBE_FILE,
    VisualTargetObservation,
    VisualTargetProbe,
    fit_probe,
    probe_feature_dim,
    seat_offsets_mm,
    visual_features,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest.py


def test_seat_offsets_are_the_move_to_where_the_demonstration_ends_in_mm():
    proprio = np.zeros((3, 17))
    proprio[:, 0] = [0.010, 0.004, 0.001]  # x [m]
    proprio[:, 1] = [-0.02, -0.02, -0.02]
    proprio[:, 2] = [0.3, 0.2, 0.1]  # height does not enter
    np.testing.assert_allclose(seat_offsets_mm(proprio), [[-9.0, 0.0], [-3.0, 0.0], [0.0, 0.0]], atol=1e-9)
    with pytest.raises(ValueError, match="proprio"):
        seat_offsets_mm(np.zeros(17))


class _SeatDataset:
    """Twenty episodes of 12 frames moving toward a seat: the image shows a bright column at ``64 + 2 · x-offset``
    (the seat's x is in the image), while the seat's y is a per-episode amount the image says nothing about."""

    num_episodes = 20

    def episode(self, index: int) -> dict:
        rng = np.random.default_rng(index)
        seat = np.array([rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02)])
        start = np.zeros(2)
        fraction = np.linspace(0, 1, 12)[:, None]
        proprio = np.zeros((12, 17), np.float32)
        proprio[:, :2] = start + fraction * (seat - start)
        frames = np.zeros((12, 128, 128, 3), np.uint8)
        for row, tcp in enumerate(proprio[:, :2]):
            column = int(round(64 + 2 * (seat[0] - tcp[0]) * 1000))
            frames[row, :, column - 1 : column + 2] = 255
        return {"proprio": torch.as_tensor(proprio), "wrist_rgb": torch.as_tensor(frames)}


def test_the_probe_reads_the_seat_the_image_shows_and_not_the_one_it_hides():
    probe, report = fit_probe(ColumnEncoder(sigma_px=8), _SeatDataset(), ridge=1e-3, folds=5, frame_stride=1)
    assert report["frames"] == 240 and report["episodes"] == 20
    assert report["x"]["r2"] > 0.9 and report["x"]["mae_mm"] < 2  # held-out episodes
    assert report["y"]["target_std_mm"] > 3 and report["y"]["r2"] < 0.3  # nothing in the image to read
    assert sum(entry["frames"] for entry in report["error_by_distance_mm"]) == 240
    episode = _SeatDataset().episode(3)
    predicted = probe.predict(visual_features(ColumnEncoder(sigma_px=8), episode["wrist_rgb"]))
    np.testing.assert_allclose(predicted[:, 0], seat_offsets_mm(episode["proprio"].numpy())[:, 0], atol=2.0)


def test_a_probe_file_round_trips_and_a_bad_one_is_refused_by_name(tmp_path):
    rng = np.random.default_rng(0)
    probe = VisualTargetProbe(rng.normal(size=8), rng.normal(size=(8, 2)), rng.normal(size=2))
    path = probe.save(tmp_path / PROBE_FILE)
    loaded = VisualTargetProbe.load(path, feature_dim=8)
    features = rng.normal(size=(4, 8))
    np.testing.assert_array_equal(loaded.predict(features), probe.predict(features))
    with pytest.raises(ValueError, match="another model"):
        VisualTargetProbe.load(path, feature_dim=16)
    path.write_bytes(path.read_bytes()[:40])  # truncated
    with pytest.raises(ValueError, match=PROBE_FILE):
        VisualTargetProbe.load(path)
    with pytest.raises(ValueError, match="finite"):
        VisualTargetProbe(np.zeros(2), np.full((2, 2), np.nan), np.zeros(2))
    with pytest.raises(ValueError, match=r"\(D, 2\)"):
        VisualTargetProbe(np.zeros(2), np.zeros((3, 2)), np.zeros(2))


@pytest.fixture(scope="module")
def base_model() -> VTWAM:
    torch.manual_seed(0)
    return VTWAM(VTWAMConfig.tiny("vtwam")).eval()


def test_the_residual_env_gives_the_probes_reading_and_the_actor_reads_it(base_model, tmp_path):
    dim = probe_feature_dim(base_model)
    rng = np.random.default_rng(1)
    VisualTargetProbe(np.zeros(dim), rng.normal(size=(dim, 2)) * 0.1, np.array([5.0, -3.0])).save(tmp_path / PROBE_FILE)
    config = ResidualConfig(task="InsertPlug", visual_target=True, max_episode_steps=20)
    env = config_env(config, base_model, run_dir=tmp_path)
    assert isinstance(env.env, VisualTargetObservation)  # inside the residual wrapper, which evaluation reads
    observation, _ = env.reset(seed=0)
    expected = env.env.probe.predict(visual_features(base_model, observation["wrist_rgb"][None]))[0]
    assert observation[OBS_KEY].shape == (2,) and observation[OBS_KEY].dtype == np.float32
    np.testing.assert_allclose(observation[OBS_KEY], expected, rtol=1e-5)
    observation, *_ = env.step(np.zeros(7, np.float32))
    assert env.observation_space[OBS_KEY].contains(observation[OBS_KEY])

    dims = observation_dims(env)
    assert residual_input_keys(dims)[-1] == OBS_KEY and dims[OBS_KEY] == 2
    actor = make_residual_actor(dims)
    with torch.no_grad():  # a trained-looking head, so that the output depends on its inputs
        actor.module[0].module.mean.head.weight.normal_()
    inputs = {key: torch.as_tensor(observation[key], dtype=torch.float32) for key in actor.in_keys}
    moved = dict(inputs, **{OBS_KEY: inputs[OBS_KEY] + 10.0})
    from tensordict import TensorDict

    loc = [actor.module[0](TensorDict(values, batch_size=[])).get("loc") for values in (inputs, moved)]
    assert not torch.allclose(loc[0], loc[1])  # the seat's reading reaches the residual
    env.close()

    with pytest.raises(ValueError, match="run folder"):
        config_env(config, base_model)
    with pytest.raises(ValueError, match="seat"):
        ResidualConfig(task="WipeVase", visual_target=True).validate()


def test_the_seat_servo_steers_toward_the_target_and_the_learnt_mean_adds_to_it():
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from vtwam_policy.residual import seat_servo

    config = ResidualConfig(task="InsertPlug", scale=0.25, visual_target=True, seat_servo_gain=0.5)
    gain, step_mm = seat_servo(config)
    assert (gain, step_mm) == (0.5, pytest.approx(1.25))  # 5 mm a step at full scale, times 0.25
    dims = {"proprio": 17, "tactile_features": 14, "base_action": 7, OBS_KEY: 2}
    actor = make_residual_actor(dims, seat_servo=(gain, step_mm))
    observation = TensorDict({key: torch.zeros(size) for key, size in dims.items()}, batch_size=[])
    observation[OBS_KEY] = torch.tensor([1.25, -40.0])  # one step's worth in x, far off in -y
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        residual = actor(observation.clone())["action"]
    assert residual[0] == pytest.approx(np.tanh(1.5 * np.tanh(0.5 / 1.5)), abs=1e-5)  # about half the offset
    assert residual[1] == pytest.approx(-np.tanh(1.5), abs=1e-4)  # toward a far target, saturated before tanh does
    loc = actor.module[0](observation.clone())["loc"].detach()
    assert loc[1] == pytest.approx(-1.5, abs=1e-4)  # the pre-tanh mean stays where log-probabilities mean something
    assert torch.all(residual[2:] == 0)
    with torch.no_grad():
        actor.module[0].module.mean.head.bias[2] = 0.3  # the learnt part moves z on top of the servo
        residual = actor(observation.clone())["action"]
    assert residual[2] == pytest.approx(np.tanh(0.3), abs=1e-5)
    assert residual[0] == pytest.approx(np.tanh(1.5 * np.tanh(0.5 / 1.5)), abs=1e-5)
    assert make_residual_actor(dims)(observation.clone())["loc"].abs().max() == 0  # no servo: starts at 0
    with pytest.raises(ValueError, match="visual_target"):
        make_residual_actor({k: v for k, v in dims.items() if k != OBS_KEY}, seat_servo=(gain, step_mm))
    with pytest.raises(ValueError, match="seat_servo_gain"):
        ResidualConfig(task="InsertPlug", seat_servo_gain=0.5).validate()  # without visual_target
    with pytest.raises(ValueError, match="seat_servo_gain"):
        ResidualConfig(task="InsertPlug", visual_target=True, seat_servo_gain=0.5, backend="sb3").validate()


def test_a_run_that_starts_as_a_servo_is_selected_against_its_own_start_not_the_base(tmp_path, monkeypatch):
    """The servo is not the base: its validation score is measured at frames 0 and is the candidate to beat."""
    from vtwam_policy import residual
    from vtwam_policy.evaluation import EVAL_KEYS

    scores = {"base (validation)": 0.0, "starting residual (validation)": 0.3, "base+residual (validation)": 0.2}

    def fake_evaluation(env, residual_fn, trials, label, checkpoint, progress=False, seed_base=0):
        mean = scores[label]
        return {key: None for key in EVAL_KEYS} | {"trials": trials, "seeds": list(range(trials)),
                                                    "scores": [mean] * trials, "mean_score": mean}

    monkeypatch.setattr(residual, "evaluate_residual", fake_evaluation)
    config = ResidualConfig(task="InsertPlug", visual_target=True, seat_servo_gain=0.5, eval_trials=4)
    log = residual.RunLog(tmp_path, 0, 10, progress=False)
    written = []
    validator = residual.Validator(None, config, tmp_path, log, written.append, starting_residual_fn=lambda o: o)
    assert validator.selection.score == 0.3 and validator.selection.frames == 0 and len(written) == 1
    assert residual.read_jsonl(tmp_path / residual.CURVE_FILE)[0] == {
        "frames": 0, "wall_s": 0.0, "validation_score": 0.3, "base_validation_score": 0.0, "selected": True}
    validator.evaluate(lambda o: o, 2_000, 60.0, "checkpoint")  # 0.2 < the servo's 0.3: the servo stays selected
    assert validator.selection.frames == 0 and len(written) == 1
    resumed = residual.Validator(None, config, tmp_path, log, written.append, starting_residual_fn=lambda o: o)
    assert resumed.selection.score == 0.3 and len(residual.read_jsonl(tmp_path / residual.CURVE_FILE)) == 2
    log.close()


def test_the_probe_is_fitted_on_the_data_the_base_was_trained_on_given_its_run_or_a_checkpoint(tmp_path):
    from vtwam_policy.train import RUN_FORMAT_VERSION, TrainConfig
    from vtwam_policy.visual_target import base_training_data

    data = tmp_path / "demos"
    data.mkdir()
    run = tmp_path / "run"
    (run / "checkpoints" / "step_0000010").mkdir(parents=True)
    (run / "checkpoints" / "step_0000010" / "config.json").write_text("{}")  # a checkpoint's own model config
    payload = {"format_version": RUN_FORMAT_VERSION, "train": TrainConfig(data=str(data)).to_dict(),
               "model": VTWAMConfig.tiny().to_dict()}
    (run / "config.json").write_text(json.dumps(payload))
    assert base_training_data(run) == data
    assert base_training_data(run / "checkpoints" / "step_0000010") == data
    data.rmdir()
    with pytest.raises(ValueError, match="not here"):
        base_training_data(run)

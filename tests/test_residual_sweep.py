"""The six-task residual sweep (vtwam_policy/residual_sweep.py): bases from Table I, resume rules, the summary.

Run folders here are written by hand (a finished run is its config.json and eval.json), so nothing trains; the
training itself is tested end to end in tests/test_residual.py.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from vtwam_policy.residual import ResidualConfig
from vtwam_policy.residual_sweep import (
    SWEEP_DEFAULTS,
    TASK_SCALES,
    TASK_SEAT_SERVO_GAIN,
    run_sweep,
    run_task,
    summarise,
    summary_markdown,
    sweep_config,
    table1_base,
)


def _table1(tmp_path: Path, tasks: list[str]) -> Path:
    cells = []
    for task in tasks:
        run = tmp_path / "runs" / f"{task}-vtwam-s0-abc"
        (run / "checkpoints" / "step_0003000").mkdir(parents=True)
        cells.append({"task": task, "variant": "vtwam", "seed": 0, "checkpoint": str(run / "checkpoints" /
                                                                                     "step_0003000")})
        cells.append({"task": task, "variant": "fastwam", "seed": 0, "checkpoint": "elsewhere"})
    path = tmp_path / "table1.json"
    path.write_text(json.dumps({"cells": cells}))
    return path


def _payload(base_scores: list[float], residual_scores: list[float], frames: int = 120_000) -> dict:
    seeds = [100_000 + i for i in range(len(base_scores))]

    def side(scores):
        return {"scores": scores, "seeds": seeds, "trials": len(scores), "mean_score": float(np.mean(scores)),
                "residual_scale": 0.25}

    return {"base": side(base_scores), "residual": side(residual_scores), "frames": frames, "wall_s": 1800.0,
            "improvement": float(np.mean(residual_scores) - np.mean(base_scores)), "selected_frames": 40_000,
            "selected_validation_score": 0.8,
            "curve": [{"frames": 20_000, "validation_score": 0.6, "base_validation_score": 0.35}]}


def _finished_run(runs: Path, config: ResidualConfig, payload: dict) -> Path:
    run = runs / f"{config.task}-torchrl"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps(config.to_dict()))
    (run / "eval.json").write_text(json.dumps(payload))
    (run / "curve.jsonl").write_text(json.dumps(payload["curve"][0] | {"wall_s": 600.0}) + "\n")
    return run


def test_table1_base_is_the_vtwam_seed_0_cell_and_missing_cells_name_the_command(tmp_path):
    table1 = _table1(tmp_path, ["PeelCucumber"])
    assert table1_base("PeelCucumber", table1) == str(tmp_path / "runs" / "PeelCucumber-vtwam-s0-abc")
    with pytest.raises(ValueError, match="reproduce.py table1 --tasks WipeBoard"):
        table1_base("WipeBoard", table1)
    with pytest.raises(ValueError, match="does not exist"):
        table1_base("PeelCucumber", tmp_path / "absent.json")


def test_sweep_config_takes_the_task_scale_and_explicit_flags_win(tmp_path):
    table1 = _table1(tmp_path, ["PeelCucumber"])
    config = sweep_config("PeelCucumber", table1, {})
    assert config.scale == TASK_SCALES["PeelCucumber"] and config.total_frames == SWEEP_DEFAULTS["total_frames"]
    assert config.gripper_scale == 0.0 and config.test_trials == 100
    assert sweep_config("PeelCucumber", table1, {"scale": 0.5}).scale == 0.5
    assert not config.visual_target and config.seat_servo_gain is None  # touch only off the insertion tasks


def test_the_insertion_tasks_read_the_visual_target_and_start_as_a_seat_servo(tmp_path):
    table1 = _table1(tmp_path, ["InsertPlug"])
    config = sweep_config("InsertPlug", table1, {})
    assert config.visual_target and config.seat_servo_gain == TASK_SEAT_SERVO_GAIN["InsertPlug"]
    sac = sweep_config("InsertPlug", table1, {"backend": "sb3", "algo": "sac"})
    assert sac.visual_target and sac.seat_servo_gain is None  # the servo lives in torchrl's actor
    payload = _payload([0.0] * 4, [0.5] * 4) | {"residual_settings": {"visual_target": True, "seat_servo_gain": 0.5}}
    assert summary_markdown(summarise({"InsertPlug": payload})).count("| touch + visual target, servo 0.5 |") == 1
    assert summarise({"InsertPlug": _payload([0.0] * 4, [0.5] * 4)})["rows"][0]["inputs"] == "touch"  # older runs


def test_summary_pairs_base_and_residual_on_the_same_seeds():
    summary = summarise({"PeelCucumber": _payload([0.0, 0.5] * 50, [1.0, 0.5] * 50),
                         "WipeVase": _payload([1.0] * 100, [1.0] * 100)})
    peel, vase = summary["rows"]
    assert peel["improvement"] == pytest.approx(0.5)
    low, high = peel["improvement_ci95"]
    assert 0.35 < low <= 0.5 <= high < 0.65  # a paired difference: half the trials gain 1.0, half gain 0
    assert vase["improvement_ci95"] == (0.0, 0.0)
    assert summary["mean"]["base"] == pytest.approx(0.625) and summary["mean"]["residual"] == pytest.approx(0.875)
    mismatched = _payload([0.0] * 4, [1.0] * 4)
    mismatched["residual"]["seeds"] = [200_000 + i for i in range(4)]
    with pytest.raises(ValueError, match="different seeds"):
        summarise({"PeelCucumber": mismatched})


def test_sweep_collects_finished_runs_copies_results_and_refuses_changed_settings(tmp_path):
    table1 = _table1(tmp_path, ["PeelCucumber", "WipeBoard"])
    runs, results = tmp_path / "residual_runs", tmp_path / "results"
    config = sweep_config("PeelCucumber", table1, {})
    _finished_run(runs, config, _payload([0.0] * 10, [1.0] * 10))
    summary = run_sweep(["PeelCucumber", "WipeBoard"], {}, table1, runs, results, train=False)
    assert [row["task"] for row in summary["rows"]] == ["PeelCucumber"]  # WipeBoard has no finished run
    assert (results / "PeelCucumber" / "eval.json").is_file() and (results / "PeelCucumber" / "curve.jsonl").is_file()
    markdown = (results / "summary.md").read_text()
    assert "| PeelCucumber | 0.25 | touch | 0.000 [0.000, 0.000] | 1.000 [1.000, 1.000] | +1.000" in markdown
    assert json.loads((results / "summary.json").read_text())["rows"][0]["frames"] == 120_000
    assert (results / "summary.png").stat().st_size > 1000
    assert run_task(config, runs) == runs / "PeelCucumber-torchrl"  # finished: read, not trained again
    with pytest.raises(ValueError, match="other settings"):
        run_task(sweep_config("PeelCucumber", table1, {"scale": 0.5}), runs)


def test_a_locked_run_is_refused_and_the_sweep_comes_back_to_it(tmp_path, monkeypatch):
    from vtwam_policy import residual_sweep
    from vtwam_policy.data import LockedError, process_lock
    from vtwam_policy.residual import train_residual

    config = ResidualConfig(task="PeelCucumber", base=str(tmp_path / "base"))
    with process_lock(tmp_path / "run.lock", "another sweep's run"):
        with pytest.raises(LockedError, match="residual run .* is being worked on"):
            train_residual(config, tmp_path / "run")
    assert not (tmp_path / "run").exists()  # nothing was written into the held folder

    table1 = _table1(tmp_path, ["WipeBoard", "PeelCucumber"])
    runs, results = tmp_path / "residual_runs", tmp_path / "results"
    for task in ("WipeBoard", "PeelCucumber"):
        _finished_run(runs, sweep_config(task, table1, {}), _payload([0.0] * 4, [0.5] * 4))
    calls = []

    def held_once(config, runs_root):
        calls.append(config.task)
        if config.task == "WipeBoard" and calls.count("WipeBoard") == 1:
            raise LockedError("held by another sweep")
        return runs_root / residual_sweep.run_name(config)

    monkeypatch.setattr(residual_sweep, "run_task", held_once)
    monkeypatch.setattr(residual_sweep, "LOCK_POLL_S", 0.0)
    summary = run_sweep(["WipeBoard", "PeelCucumber"], {}, table1, runs, results)
    assert calls == ["WipeBoard", "PeelCucumber", "WipeBoard"]
    assert [row["task"] for row in summary["rows"]] == ["WipeBoard", "PeelCucumber"]  # the sweep's order


def test_capacity_force_rule_presses_less_above_target_more_below_and_nothing_in_free_space():
    import importlib.util

    import gymnasium as gym

    script = Path(__file__).resolve().parents[1] / "scripts" / "residual_capacity.py"
    spec = importlib.util.spec_from_file_location("residual_capacity", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    env = gym.make("VTWAM/PeelCucumber-v0", camera=False, max_episode_steps=5)
    observation, _ = env.reset(seed=3)
    assert module.expert_target(env) == 4.0
    rule = module.force_rule(env, target=4.0, gain=0.15)
    free = {"tactile": np.zeros_like(observation["tactile"])}
    assert np.all(rule(free) == 0)  # step 0: tares at zero load
    env.step(np.zeros(7, np.float32))
    stiffness = env.unwrapped.sensor_config.taxel_shear_stiffness
    taxels = observation["tactile"][0].size

    def pressing(newtons: float) -> dict:
        tactile = np.zeros_like(observation["tactile"])
        tactile[0] = -newtons / (stiffness * taxels)  # the left pad's shear along the fingers carries the load
        return {"tactile": tactile}

    assert rule(pressing(14.0))[2] == pytest.approx(1.0)  # 10 N too hard: full upward correction
    assert rule(pressing(2.0))[2] == pytest.approx(-0.3)  # 2 N too light: press down
    assert np.all(rule(pressing(0.2)) == 0)  # below the contact threshold: free space
    assert np.count_nonzero(rule(pressing(2.0))) == 1  # only the height
    env.close()


def _finished_results(results: Path, config: ResidualConfig, payload: dict | None) -> Path:
    from vtwam_policy.residual_sweep import algorithm_suffix

    folder = results / f"{config.task}{algorithm_suffix(config)}"
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps(config.to_dict()))
    if payload is not None:
        (folder / "eval.json").write_text(json.dumps(payload))
        (folder / "curve.jsonl").write_text("".join(json.dumps(row | {"wall_s": 600.0}) + "\n"
                                                    for row in payload["curve"]))
    return folder


def test_each_learner_keeps_its_results_and_the_learners_are_compared_per_task_on_shared_seeds(tmp_path):
    from vtwam_policy.residual_sweep import LEARNERS_NAME, algorithm_label, algorithm_suffix, write_comparison

    table1 = _table1(tmp_path, ["PeelCucumber", "WipeBoard"])
    runs, results = tmp_path / "residual_runs", tmp_path / "results"
    sac = sweep_config("PeelCucumber", table1, {"backend": "sb3", "algo": "sac"})
    assert (algorithm_suffix(sac), algorithm_label(sac)) == ("-sb3-sac", "SB3 SAC") and sac.reward_scale == 20.0
    ppo = sweep_config("PeelCucumber", table1, {})
    assert (algorithm_suffix(ppo), algorithm_label(ppo)) == ("", "torchrl PPO")
    run = runs / "PeelCucumber-sb3-sac"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps(sac.to_dict()))
    (run / "eval.json").write_text(json.dumps(_payload([0.0, 0.5] * 5, [1.0, 0.5] * 5)))
    run_sweep(["PeelCucumber"], {"backend": "sb3", "algo": "sac"}, table1, runs, results, train=False)
    assert (results / "PeelCucumber-sb3-sac" / "eval.json").is_file() and not (results / "PeelCucumber").exists()
    assert "(SB3 SAC)" in (results / "summary-sb3-sac.md").read_text() and not (results / "summary.md").exists()
    assert "No task has runs of two learners" in (results / f"{LEARNERS_NAME}.md").read_text()

    ppo_folder = _finished_results(results, ppo, None)  # started: its validation curve only
    (ppo_folder / "curve.jsonl").write_text(json.dumps({"frames": 20_000, "wall_s": 300.0, "validation_score": 0.45})
                                            + "\n")
    (ppo_folder / "eval_base_validation.json").write_text(json.dumps({"mean_score": 0.35}))
    (block,) = write_comparison(results)["tasks"]
    assert [row["learner"] for row in block["test"]] == ["SB3 SAC"]  # only finished runs are tested
    assert [(run["learner"], run["finished"]) for run in block["validation"]] == [("torchrl PPO", False),
                                                                                  ("SB3 SAC", True)]
    assert block["validation"][0]["curve"] == [{"frames": 20_000, "validation_score": 0.45, "wall_min": 5.0}]
    markdown = (results / f"{LEARNERS_NAME}.md").read_text()
    assert "| PeelCucumber | torchrl PPO (unfinished) | 0.350 | 0.450 |" in markdown

    shutil.rmtree(ppo_folder)
    _finished_results(results, ppo, _payload([0.0, 0.5] * 5, [0.5, 0.5] * 5))  # PPO gains 0.25, SAC 0.5
    _finished_results(results, sweep_config("WipeBoard", table1, {}), _payload([0.0] * 10, [0.5] * 10))
    comparison = write_comparison(results)
    (block,) = comparison["tasks"]  # WipeBoard has one learner only
    first, second = block["test"]
    assert block["task"] == "PeelCucumber" and [first["learner"], second["learner"]] == ["torchrl PPO", "SB3 SAC"]
    assert "minus_first" not in first and second["minus_first"] == pytest.approx(0.25)
    assert second["minus_first_ci95"][0] > 0  # every other trial gains 0.5, the rest are equal: paired
    assert "| PeelCucumber | SB3 SAC | 0.25 | 120000 |" in (results / f"{LEARNERS_NAME}.md").read_text()

    other = _payload([0.0] * 10, [1.0] * 10)
    other["residual"]["seeds"] = [200_000 + i for i in range(10)]
    (results / "PeelCucumber-sb3-sac" / "eval.json").write_text(json.dumps(other))
    (block,) = write_comparison(results)["tasks"]  # never raises: the sweep that writes it must go on
    assert [row["learner"] for row in block["test"]] == ["torchrl PPO"]
    assert block["tested_on_other_seeds"] == ["SB3 SAC"]
    assert "SB3 SAC left out, tested on other seeds" in (results / f"{LEARNERS_NAME}.md").read_text()


def test_summarising_needs_no_weights_but_training_does(tmp_path):
    table1 = _table1(tmp_path, ["PeelCucumber"])
    runs, results = tmp_path / "residual_runs", tmp_path / "results"
    _finished_run(runs, sweep_config("PeelCucumber", table1, {}), _payload([0.0] * 4, [0.5] * 4))
    shutil.rmtree(tmp_path / "runs" / "PeelCucumber-vtwam-s0-abc")  # a fresh clone: weights are not committed
    summary = run_sweep(["PeelCucumber"], {}, table1, runs, results, train=False)
    assert [row["task"] for row in summary["rows"]] == ["PeelCucumber"]
    shutil.rmtree(runs)  # nor the run folders: the results hold a copy of each finished run
    again = run_sweep(["PeelCucumber"], {}, table1, runs, results, train=False)
    assert again["rows"] == summary["rows"] and "| PeelCucumber |" in (results / "summary.md").read_text()
    with pytest.raises(ValueError, match="other settings"):  # the committed copy is checked as a run folder is
        run_sweep(["PeelCucumber"], {"total_frames": 60_000}, table1, runs, results, train=False)
    assert run_sweep([], {"backend": "sb3", "algo": "sac"}, table1, runs, results, train=False)["rows"] == []
    assert (results / "summary-sb3-sac.md").is_file()  # the learner's name, even before any of its runs
    with pytest.raises(ValueError, match="--rebuild-weights"):
        run_sweep(["PeelCucumber"], {}, table1, runs, results)


def test_summarising_copies_a_started_run_for_its_curve_and_leaves_finished_copies_alone(tmp_path):
    from vtwam_policy.residual_sweep import LEARNERS_NAME

    table1 = _table1(tmp_path, ["PeelCucumber"])
    runs, results = tmp_path / "residual_runs", tmp_path / "results"
    _finished_run(runs, sweep_config("PeelCucumber", table1, {}), _payload([0.0] * 4, [0.5] * 4))
    sac = sweep_config("PeelCucumber", table1, {"backend": "sb3", "algo": "sac"})
    started = runs / "PeelCucumber-sb3-sac"
    started.mkdir()
    (started / "config.json").write_text(json.dumps(sac.to_dict()))
    (started / "curve.jsonl").write_text(json.dumps({"frames": 20_000, "wall_s": 60.0, "validation_score": 0.1}))
    run_sweep(["PeelCucumber"], {"backend": "sb3", "algo": "sac"}, table1, runs, results, train=False)
    assert (results / "PeelCucumber-sb3-sac" / "curve.jsonl").is_file()
    assert not (results / "PeelCucumber-sb3-sac" / "eval.json").exists()
    run_sweep(["PeelCucumber"], {}, table1, runs, results, train=False)  # the PPO run's copy, for the comparison
    assert "SB3 SAC (unfinished)" in (results / f"{LEARNERS_NAME}.md").read_text()

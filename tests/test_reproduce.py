"""The Table I sweep (finetune/reproduce.py) and its statistics (vtwam_policy.stats).

Intervals have their textbook values and pair variants on shared trial seeds; the sweep runs its cells in
order, writes one JSON per cell and the whole table after each, skips finished cells and re-evaluates
without retraining when only the evaluation is missing."""

from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from vtwam_policy.config import parse_config_override
from vtwam_policy.stats import bootstrap_mean_interval, paired_task_draws, percentile_interval, wilson_interval

REPO = Path(__file__).resolve().parents[1]


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"{name}_cli", REPO / "finetune" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # (its dataclasses look their module up there)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def reproduce():
    return _load("reproduce")


# ----------------------------------------------------------------------------------- statistics


def test_wilson_interval_matches_textbook_values():
    assert wilson_interval(10, 20) == pytest.approx((0.2993, 0.7007), abs=1e-4)
    low, high = wilson_interval(0, 20)
    assert low == pytest.approx(0.0, abs=1e-12) and high == pytest.approx(0.1611, abs=1e-4)
    assert wilson_interval(20, 20)[1] == 1.0
    with pytest.raises(ValueError):
        wilson_interval(21, 20)


def test_bootstrap_interval_brackets_the_mean_and_narrows_with_trials():
    rng = np.random.default_rng(0)
    few = rng.choice([0.0, 0.5, 1.0], size=20)
    many = np.tile(few, 5)  # the same score distribution, five times the trials
    low, high = bootstrap_mean_interval(few)
    assert low < few.mean() < high
    many_low, many_high = bootstrap_mean_interval(many)
    assert (many_high - many_low) < 0.6 * (high - low)  # ~1/sqrt(5) as wide
    assert bootstrap_mean_interval([1.0] * 30) == (1.0, 1.0)
    with pytest.raises(ValueError, match="NaN"):
        bootstrap_mean_interval([0.5, float("nan")])


def test_paired_draws_cancel_the_scene_variance_shared_by_variants():
    rng = np.random.default_rng(1)
    scene_difficulty = rng.random(100)
    easy_for_both = (scene_difficulty > 0.5).astype(float)
    better = np.maximum(easy_for_both, (scene_difficulty > 0.4).astype(float))  # also solves 10 % more scenes
    draws = paired_task_draws({"T": {"a": better[None], "b": easy_for_both[None]}})
    paired = percentile_interval(draws["T"]["a"] - draws["T"]["b"])
    assert paired[0] > 0  # the 10 % difference is certain when trials are paired
    independent = percentile_interval(
        draws["T"]["a"] - np.random.default_rng(2).permutation(draws["T"]["b"])
    )  # the same draws, unpaired
    assert independent[0] < 0 < independent[1]


def test_config_overrides_parse_json_or_keep_strings():
    assert parse_config_override("visual_patch=4") == ("visual_patch", 4)
    assert parse_config_override('visual_expert={"width": 8, "ffn_width": 16}')[1] == {"width": 8, "ffn_width": 16}
    assert parse_config_override("visual_tokenizer=wan") == ("visual_tokenizer", "wan")
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_config_override("visual_patch")


def test_bc_refuses_an_unknown_model_field(tmp_path):
    bc = _load("bc")
    with pytest.raises(SystemExit, match="no_such_field"):
        bc.resolve_config(bc.parse_args(["--model", "no_such_field=3", "--out", str(tmp_path / "run")]))
    config, _ = bc.resolve_config(bc.parse_args(["--model", "visual_patch=4", "--preset", "tiny"]))
    assert config.model_config().visual_patch == 4 and config.model_config().visual_tokens_per_frame == 16


# ----------------------------------------------------------------------------------- the sweep


def test_default_plan_runs_vtwam_on_every_task_first_and_second_seeds_last(reproduce):
    tasks = list(reproduce.SURFACE_TASKS + reproduce.INSERTION_TASKS)
    plan = reproduce.table1_cells(tasks, list(reproduce.TABLE1_VARIANTS), None)
    assert [c.variant for c in plan[:6]] == ["vtwam"] * 6 and {c.task for c in plan[:6]} == set(tasks)
    assert len(plan) == 18 + 6  # three variants on six tasks, plus the second seed of two tasks
    second = plan[18:]
    assert all(c.seed == 1 for c in second) and {c.task for c in second} == {"WipeVase", "InsertPlug"}
    explicit = reproduce.table1_cells(["WipeVase"], ["vtwam"], [2, 0])
    assert [c.name for c in explicit] == ["WipeVase-vtwam-s0", "WipeVase-vtwam-s2"]


def _fake_cell(task: str, variant: str, seed: int, scores: list[float]) -> dict:
    return {
        "task": task,
        "variant": variant,
        "seed": seed,
        "trials": len(scores),
        "scores": scores,
        "mean": float(np.mean(scores)),
        "ci95": bootstrap_mean_interval(scores),
        "paper_protocol": {"trials": 20, "mean": float(np.mean(scores[:20]))},
        "final_loss_a": 0.1,
        "train_wall_s": 60.0,
        "eval_wall_s": 30.0,
    }


def test_training_seed_spread_separates_retraining_from_trial_noise(reproduce, tmp_path):
    rng = np.random.default_rng(1)
    # Deterministic trials (no trial noise): all the spread is training. Then two seeds of the same noisy scores:
    # seed means equal, so retraining adds nothing and the pooled SD is floored at 0.
    cells = [_fake_cell("WipeVase", "vtwam", 0, [0.8] * 100), _fake_cell("WipeVase", "vtwam", 1, [0.6] * 100)]
    spread = reproduce.training_seed_spread(cells + [_fake_cell("WipeBoard", "vtwam", 0, [0.0] * 100)])
    (group,) = spread["groups"]  # WipeBoard has one seed: no spread to measure
    assert group["range"] == pytest.approx(0.2) and group["trial_sd_of_one_mean"] == pytest.approx(0, abs=1e-12)
    assert spread["training_sd"] == pytest.approx(group["seed_mean_sd"]) == pytest.approx(0.2 / 2**0.5)
    noisy = list(rng.choice([0.0, 1.0], 100))
    same = reproduce.training_seed_spread([_fake_cell("InsertPlug", "fastwam", s, noisy) for s in (0, 1)])
    assert same["groups"][0]["range"] == 0 and same["training_sd"] == 0
    assert same["groups"][0]["trial_sd_of_one_mean"] == pytest.approx(np.std(noisy, ddof=1) / 10)
    cells.append(_fake_cell("WipeVase", "fastwam", 0, [0.5] * 100))
    summary = reproduce.summarise_table1(cells, tmp_path)
    assert "Pooled training SD beyond the trials' own noise: 0.141" in (tmp_path / "table1.md").read_text()
    assert summary["training_seeds"]["groups"][0]["seed_means"] == [0.8, 0.6]
    # VT-WAM (two seeds) − Fast-WAM (one): no trial noise, so the interval is the training SD's alone,
    # sqrt(0.02 * (1/2 + 1)) = 0.173 a side of the +0.2 difference
    low, high = summary["differences"]["vtwam-fastwam"]["ci95_with_training"]
    assert (low, high) == pytest.approx((0.2 - 1.96 * 0.03**0.5, 0.2 + 1.96 * 0.03**0.5))


def test_summary_lays_out_the_papers_table(reproduce, tmp_path):
    rng = np.random.default_rng(0)
    tasks = reproduce.SURFACE_TASKS + reproduce.INSERTION_TASKS
    cells = [_fake_cell(t, "vtwam", 0, list(rng.choice([0.5, 1.0], 100))) for t in tasks]
    cells += [_fake_cell(t, "fastwam", 0, list(rng.choice([0.0, 0.5], 100))) for t in tasks[:3]]
    cells += [_fake_cell(t, "dp_tactile", 0, [0.0] * 100) for t in tasks[1:3]]
    summary = reproduce.summarise_table1(cells, tmp_path)
    assert set(summary["averages"]["vtwam"]) == {"surface", "insertion", "all"}
    assert set(summary["averages"]["fastwam"]) == {"surface"}  # no six-task mean from three tasks
    difference = summary["differences"]["vtwam-fastwam"]
    assert difference["tasks"] == list(tasks[:3]) and difference["ci95"][0] > 0.3
    baselines = summary["differences"]["fastwam-dp_tactile"]  # the paper's second ordering, on shared tasks
    assert baselines["tasks"] == list(tasks[1:3]) and 0.15 < baselines["ci95"][0] < baselines["mean"] < 0.35
    assert set(summary["differences"]) == {"vtwam-fastwam", "vtwam-dp_tactile", "fastwam-dp_tactile"}
    markdown = (tmp_path / "table1.md").read_text()
    vtwam_row = next(line for line in markdown.splitlines() if line.startswith("| VT-WAM |"))
    assert vtwam_row.count("[") == 6 + 3  # six tasks, two group means, the overall mean
    assert (tmp_path / "table1.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "table1.json").read_text())["entries"]["vtwam"]["WipeVase"]["trials"] == 100


def test_table2_reports_the_papers_orderings_with_their_intervals(reproduce, tmp_path):
    rng = np.random.default_rng(1)
    levels = {"fastwam": 0.2, "sym": 0.4, "asym_t0": 0.3, "asym_tseq": 0.6, "vtwam": 0.6}  # M4 = M3 here
    cells = [
        _fake_cell(task, variant, seed, list((rng.random(100) < level).astype(float)))
        for task in reproduce.TABLE2_TASKS
        for variant, level in levels.items()
        for seed in (0, 1)
    ]
    cells.append(_fake_cell("WipeBoard", "vtwam", 0, [1.0] * 100))  # not a Table II cell
    summary = reproduce.summarise_table2(cells, tmp_path)
    assert len(summary["cells"]) == 20 and summary["entries"]["vtwam"]["WipeVase"]["seeds"] == [0, 1]
    orderings = summary["orderings"]["InsertTube"]
    assert set(orderings) == {"vtwam>asym_tseq", "asym_tseq>sym", "sym>fastwam", "asym_tseq>asym_t0"}
    assert orderings["sym>fastwam"]["ci95"][0] > 0 and orderings["sym>fastwam"]["paper"] == 15
    low, high = orderings["vtwam>asym_tseq"]["ci95"]
    assert low < 0 < high  # equal levels: the interval says the order is not shown
    markdown = (tmp_path / "table2.md").read_text()
    assert "| M4 | vtwam |" in markdown and "M1 − M0" in markdown
    assert (tmp_path / "table2.png").stat().st_size > 10_000


def test_table2_defaults_to_its_tasks_variants_and_two_seeds(reproduce):
    args = reproduce.parse_args(["table2"])
    assert args.tasks == ["WipeVase", "InsertTube"] and args.seeds == [0, 1] and len(args.variants) == 5
    plan = reproduce.table1_cells(args.tasks, args.variants, args.seeds)
    assert len(plan) == 20 and plan[0].name == "WipeVase-fastwam-s0"
    assert reproduce.parse_args(["table1"]).seeds is None  # Table I's own seed rule


def test_committed_cells_stay_finished_and_bf16_is_another_run(reproduce):
    """The committed Table I cells were trained in fp32 before TrainConfig had a precision: the sweep's default
    settings still match them (so they are not retrained), and --precision bf16 has other settings (a new run)."""
    committed = json.loads((REPO / "results" / "paper" / "table1" / "cells" / "WipeVase-vtwam-s0.json").read_text())
    cell = reproduce.Cell("WipeVase", "vtwam", 0)
    args = reproduce.parse_args(["table1"])
    assert args.precision == "fp32"
    assert reproduce.cell_settings(reproduce.cell_train_config(cell, args), 100) == committed["settings"]
    bf16 = reproduce.cell_train_config(cell, reproduce.parse_args(["table1", "--precision", "bf16"]))
    assert reproduce.cell_settings(bf16, 100)["train"]["precision"] == "bf16"


def test_sweep_skips_finished_cells_and_re_evaluates_without_retraining(reproduce, tmp_path, monkeypatch):
    from vtwam_policy.data import collect_demonstrations

    collect_demonstrations("WipeVase", 1, tmp_path / "data" / "WipeVase", disturbed_fraction=0.0, workers=1)
    real_evaluate, real_train, trainings = reproduce.evaluate_policy, reproduce.train, []

    def short_evaluation(*args, **kwargs):  # 20 trials of 3 steps: the protocol's bookkeeping, not its score
        return real_evaluate(*args, **kwargs, max_episode_steps=3)

    def counted_train(config, run_dir, **kwargs):
        trainings.append((Path(run_dir).name, kwargs.get("resume")))  # <cell>-<settings hash>
        return real_train(config, run_dir, **kwargs)

    monkeypatch.setattr(reproduce, "DEMONSTRATIONS", 1)
    monkeypatch.setattr(reproduce, "evaluate_policy", short_evaluation)
    monkeypatch.setattr(reproduce, "train", counted_train)

    def command(steps: int) -> list[str]:
        argv = ["table1", "--tasks", "WipeVase", "--variants", "vtwam", "dp_tactile", "--seeds", "0"]
        argv += ["--trials", "20", "--steps", str(steps), "--tokenizer-steps", "2", "--no-progress"]
        return argv + [
            "--data-root",
            str(tmp_path / "data"),
            "--runs",
            str(tmp_path / "runs"),
            "--results",
            str(tmp_path / "results"),
        ]

    argv = command(steps=3)
    # Another worker (a live process) holds the first cell: it is passed over, and taken once its owner is gone.
    monkeypatch.setattr(reproduce, "LOCK_POLL_S", 0.2)
    lock = tmp_path / "runs" / "table1" / "WipeVase-vtwam-s0.lock"
    lock.parent.mkdir(parents=True)
    hold = "import sys, time\nfrom vtwam_policy.data import process_lock\n"
    hold += "with process_lock(sys.argv[1], 'cell'):\n    time.sleep(4)"
    other_worker = subprocess.Popen([sys.executable, "-c", hold, str(lock)])
    deadline = time.monotonic() + 30
    while not (lock.exists() and lock.read_text().strip()) and time.monotonic() < deadline:
        time.sleep(0.05)  # its process id is written once it holds the lock
    summary = reproduce.main(argv)
    other_worker.wait()
    assert not lock.exists()
    assert [(name.rsplit("-", 1)[0], resume) for name, resume in trainings] == [
        ("WipeVase-dp_tactile-s0", False),
        ("WipeVase-vtwam-s0", False),
    ]
    assert set(summary["entries"]) == {"vtwam", "dp_tactile"}
    cells = tmp_path / "results" / "table1" / "cells"
    record = json.loads((cells / "WipeVase-vtwam-s0.json").read_text())
    assert record["trials"] == 20 and len(record["scores"]) == 20 and record["trial_seeds"] == [100000, 100019]
    # Rerun: nothing to do. Then lose one cell's result: it is evaluated again from its checkpoint, untrained.
    reproduce.main(argv)
    assert len(trainings) == 2
    (cells / "WipeVase-dp_tactile-s0.json").unlink()
    reproduce.main(argv)
    assert len(trainings) == 2 and (cells / "WipeVase-dp_tactile-s0.json").is_file()
    # A killed training resumes from its checkpoint.
    run_dir = next((tmp_path / "runs" / "table1").glob("WipeVase-vtwam-s0-*"))
    (cells / "WipeVase-vtwam-s0.json").unlink()
    checkpoints = run_dir / "checkpoints"
    (checkpoints / "LATEST").write_text("step_0000000")  # as if killed before its last checkpoint
    reproduce.main(argv)
    assert trainings[2:] == [(run_dir.name, True)]
    # Other settings (more steps) are another run: trained afresh in a folder of their own, and the table
    # is rebuilt from the cells of these settings only.
    summary = reproduce.main(command(steps=4))
    assert [resume for _, resume in trainings[3:]] == [False, False]
    assert {name for name, _ in trainings[3:]}.isdisjoint({name for name, _ in trainings[:3]})
    assert all(cell["settings"]["train"]["steps"] == 4 for cell in summary["cells"])
    # --epochs sizes each task's run by its data: one pass over the episode's windows in batches of 16.
    windows = json.loads((tmp_path / "data" / "WipeVase" / "dataset.json").read_text())["num_steps"]
    args = reproduce.parse_args([*command(steps=4), "--epochs", "0.5"])
    assert reproduce.cell_steps("WipeVase", args) == -(-windows // 32)
    with pytest.raises(ValueError, match="--epochs needs"):
        reproduce.cell_steps("WipeBoard", args)  # no data collected for it
    # A fresh clone has the cells' JSON but not their weights: --rebuild-weights retrains the missing run into the
    # folder the JSON names, and leaves the committed scores as they are.
    record_path = cells / "WipeVase-dp_tactile-s0.json"
    committed = record_path.read_text()
    lost = Path(json.loads(committed)["checkpoint"]).parent.parent
    shutil.rmtree(lost)
    count = len(trainings)
    reproduce.main([*command(steps=4), "--rebuild-weights"])
    assert trainings[count:] == [(lost.name, False)] and reproduce.trained_steps(lost) == 4
    assert record_path.read_text() == committed
    reproduce.main([*command(steps=4), "--rebuild-weights"])  # nothing is missing now
    assert len(trainings) == count + 1


def test_compare_evals_pairs_the_trials_and_refuses_other_seeds(tmp_path):
    spec = importlib.util.spec_from_file_location("compare_evals", REPO / "scripts" / "compare_evals.py")
    compare_evals = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(compare_evals)
    scene = np.random.default_rng(0).integers(0, 3, 100) / 2  # per-trial difficulty both sides share
    better = np.minimum(scene + 0.5 * (np.arange(100) % 10 == 0), 1.0)  # +0.05 on average, on the same trials
    evaluation = {"task": "WipeVase", "variant": "vtwam", "mode": "visual_cache", "trials": 100,
                  "seeds": list(range(100000, 100100)), "mean_score": float(better.mean()), "disturbance": False,
                  "checkpoint": "x", "scores": better.tolist()}
    (tmp_path / "a.json").write_text(json.dumps(evaluation))
    (tmp_path / "b.json").write_text(json.dumps({"trial_seeds": [100000, 100099], "scores": scene.tolist()}))
    summary = compare_evals.main(["--a", str(tmp_path / "a.json"), "--b", str(tmp_path / "b.json"),
                                  "--out", str(tmp_path / "out.json")])
    low, high = summary["difference"]["ci95"]
    assert summary["difference"]["mean"] == pytest.approx(better.mean() - scene.mean()) and 0 < low <= high
    assert summary["identical_trial_scores"] == np.mean(better == scene)
    assert json.loads((tmp_path / "out.json").read_text())["trials"] == 100
    (tmp_path / "c.json").write_text(json.dumps({"trial_seeds": [200000, 200099], "scores": scene.tolist()}))
    with pytest.raises(ValueError, match="other trial seeds"):
        compare_evals.compare([str(tmp_path / "a.json")], [str(tmp_path / "c.json")])
    other_task = {"trial_seeds": [100000, 100099], "scores": scene.tolist(), "task": "InsertPlug"}
    (tmp_path / "d.json").write_text(json.dumps(other_task))
    with pytest.raises(ValueError, match="task='InsertPlug'"):
        compare_evals.compare([str(tmp_path / "a.json")], [str(tmp_path / "d.json")])
    two_seeds = compare_evals.compare([str(tmp_path / "a.json")] * 2, [str(tmp_path / "b.json")] * 2)
    assert [d["mean"] for d in two_seeds["seed_differences"]] == [summary["difference"]["mean"]] * 2

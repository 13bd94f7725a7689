"""The benchmarks' measurements run and report every field (no timing is asserted: speed is measured by the
benchmarks themselves, never by tests)."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def _load_benchmark(name: str = "env_throughput"):
    """The script benchmarks/<name>.py as a module."""
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_env_throughput_reports_env_floor_and_native_sensor_floor():
    result = _load_benchmark().measure_task("VTWAM/WipeVase-v0", steps=6)
    for key in ("camera_steps_per_s", "no_camera_steps_per_s", "floor_steps_per_s", "camera_over_floor",
                "camera_over_floor_with_native_sensors", "floor_with_native_sensors_ms_median"):
        assert math.isfinite(result[key]) and result[key] > 0, key
    # The ratios are the same medians divided: floors and the camera step are on one time base.
    assert math.isclose(result["camera_over_floor"], result["step_ms_camera_median"] / result["floor_ms_median"])
    assert math.isclose(result["camera_over_floor_with_native_sensors"],
                        result["step_ms_camera_median"] / result["floor_with_native_sensors_ms_median"])
    assert result["n_substeps"] == 17


def test_env_throughput_breakdown_times_every_part_of_a_step():
    benchmark = _load_benchmark()
    result = benchmark.breakdown_task("VTWAM/WipeVase-v0", steps=6)
    assert set(result["part_ms_median"]) == set(benchmark.STEP_PARTS)
    assert all(ms > 0 for ms in result["part_ms_median"].values())
    assert result["step_ms_median"] > max(result["part_ms_median"].values())
    assert result["read_tactile_warm_ms_median"] > 0
    assert result["solve_ik_warm_ms_median"] > 0


def test_cold_numpy_calls_reports_every_call_under_every_condition():
    module = _load_benchmark("cold_numpy_calls")
    result = module.measure(rounds=3)
    names = [name for name, _ in module._calls()]
    assert set(result) == {"after_render", "after_physics", "after_sleep", "back_to_back"}
    for condition in result.values():
        assert list(condition["per_call_us_median"]) == names
        assert all(us > 0 for us in condition["per_call_us_median"].values())


def test_reference_rollouts_are_reproducible_and_compare_sees_a_signed_zero(tmp_path):
    module = _load_benchmark("reference_rollouts")
    first, second = tmp_path / "first.npz", tmp_path / "second.npz"
    arrays = module.record(["WipeVase"], steps=3, seed=0, camera=True)
    assert len(arrays) == 4 * 5 and arrays["WipeVase|False|clean|wrist_rgb"].shape == (3, 128, 128, 3)
    np.savez(first, **arrays)
    np.savez(second, **module.record(["WipeVase"], steps=3, seed=0, camera=True))
    assert module.compare(first, second) == []  # same seed, same bytes
    key = "WipeVase|True|clean|reward"
    positive, negative = tmp_path / "positive.npz", tmp_path / "negative.npz"
    np.savez(positive, **{**arrays, key: np.zeros_like(arrays[key])})
    np.savez(negative, **{**arrays, key: -np.zeros_like(arrays[key])})  # equal as numbers, not as bytes
    differences = module.compare(positive, negative)
    assert [d["array"] for d in differences] == [key] and differences[0]["max_abs_difference"] == 0.0


def test_speed_plot_draws_the_committed_reports_and_refuses_other_json(tmp_path):
    import json

    import pytest

    spec = importlib.util.spec_from_file_location("plot_speed", BENCHMARKS.parent / "scripts" / "plot_speed.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    results = BENCHMARKS / "results"
    out = module.plot([results / "env_throughput.json", results / "env_throughput_numpy.json"], tmp_path / "s.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"benchmark": "expert_scores", "results": []}))
    with pytest.raises(ValueError, match="not a benchmarks/env_throughput.py report"):
        module.plot([other], tmp_path / "t.png")


def test_render_cost_times_each_wrist_setting_against_its_reversal():
    result = _load_benchmark("render_cost").measure_task("VTWAM/InsertPlug-v0", steps=3)
    medians = result["render_ms_median"]
    assert set(medians) == {"current", "rear_parts_drawn", "mipmapped_textures", "stencil_kept", "round_scene_geoms",
                            "before"}
    assert all(ms > 0 for ms in medians.values())
    for name, ratio in result["current_over"].items():
        assert math.isclose(ratio, medians["current"] / medians[name])
    # Drawing the parts behind the camera or keeping the stencil changes no pixel; the others change few.
    assert result["largest_pixel_change"]["rear_parts_drawn"] == 0
    assert result["largest_pixel_change"]["stencil_kept"] == 0
    assert 0 < result["changed_pixels_per_frame_max"]["mipmapped_textures"] < 0.1 * result["pixels_per_frame"]
    assert result["largest_pixel_change"]["mipmapped_textures"] <= 20  # the table checker's contrast
    assert 0 < result["changed_pixels_per_frame_median"]["before"] < 0.2 * result["pixels_per_frame"]


def test_render_cost_round_geoms_variant_redraws_wipe_vase_dirt_and_restores_the_model():
    module = _load_benchmark("render_cost")
    env = __import__("gymnasium").make("VTWAM/WipeVase-v0")
    model = env.unwrapped.model
    swaps = module.round_scene_geoms(model)
    assert len(swaps) == 11  # ten dirt patches and the support's post
    types, sizes = model.geom_type.copy(), model.geom_size.copy()
    with module._SwappedGeoms(model, swaps):
        assert all(model.geom_type[g] != types[g] for g, _, _ in swaps)
    np.testing.assert_array_equal(model.geom_type, types)
    np.testing.assert_array_equal(model.geom_size, sizes)
    env.close()
    result = module.measure_task("VTWAM/WipeVase-v0", steps=2)
    assert result["changed_pixels_per_frame_max"]["round_scene_geoms"] > 0  # the dirt is in view


def test_watch_summary_counts_each_target_over_runs_and_refuses_other_reports(tmp_path):
    import json

    import pytest

    module = _load_benchmark("watch_summary")

    def row(task, camera_ms, floor_ms, native_ms):
        return {"task": task, "camera_steps_per_s": 1e3 / camera_ms, "camera_over_floor": camera_ms / floor_ms,
                "camera_over_floor_with_native_sensors": camera_ms / native_ms, "floor_ms_median": floor_ms,
                "floor_with_native_sensors_ms_median": native_ms}

    runs = [[row("A", 1.9, 1.4, 1.5), row("B", 2.2, 1.6, 1.8)],  # 526 and 455 steps/s; 1.36, 1.38 sensors off
            [row("A", 1.5, 1.2, 1.3), row("B", 1.6, 1.3, 1.4)]]
    for i, results in enumerate(runs):
        (tmp_path / f"run_{i}.json").write_text(json.dumps({"benchmark": "env_throughput", "results": results}))
    summary = module.summarise(module.load_runs(tmp_path))
    assert summary["task_measurements"] == 4 and summary["runs_with_every_task_at_least_500"] == 1
    assert summary["camera_steps_per_s_at_least_500"]["met"] == 3
    assert summary["camera_over_floor_at_most_1.3"]["met"] == 2
    assert summary["camera_over_floor_with_native_sensors_at_most_1.3"]["met"] == 4
    # bands of the target's floor (sensors off): 714, 625, 833 and 769 steps/s
    assert summary["reaching_500_by_floor_band"] == {"600-700": {"reach_500": 0, "of": 1},
                                                     "700-800": {"reach_500": 2, "of": 2},
                                                     "800-900": {"reach_500": 1, "of": 1}}
    assert summary["slowest_task_per_run"] == ["B", "B"]
    assert [steal for steal, _ in summary["steal_fraction_and_slowest_floor_per_run"]] == [None, None]
    (tmp_path / "other.json").write_text(json.dumps({"benchmark": "render_cost", "results": []}))
    with pytest.raises(ValueError, match="not a benchmarks/env_throughput.py report"):
        module.load_runs(tmp_path)


def test_steal_fraction_is_the_steal_ticks_over_all_ticks():
    _report = _load_benchmark("_report")
    before = [100, 0, 50, 800, 0, 0, 0, 50]
    after = [200, 0, 70, 870, 0, 0, 0, 60]  # 200 ticks, 10 of them stolen
    assert math.isclose(_report.steal_fraction(before, after), 0.05)
    assert _report.steal_fraction(None, after) is None and _report.steal_fraction(before, before) is None
    counters = _report.cpu_time_counters()
    assert counters is None or (len(counters) >= 8 and all(value >= 0 for value in counters))


def test_island_cost_compares_both_settings_from_the_same_states():
    result = _load_benchmark("island_cost").measure_task("VTWAM/InsertPlug-v0", steps=4)
    assert result["physics_ms_median_islands_off"] > 0 and result["physics_ms_median_islands_on"] > 0
    assert math.isclose(result["off_over_on"],
                        result["physics_ms_median_islands_off"] / result["physics_ms_median_islands_on"])
    assert result["end_states_bitwise_identical"] is True


def test_paired_runs_summary_gives_each_task_its_speedup_per_pair():
    module = _load_benchmark("paired_runs")

    def report(speeds):
        return {"results": [{"task": task, "camera_steps_per_s": v} for task, v in speeds.items()]}

    pairs = [(report({"A": 400, "B": 500}), report({"A": 440, "B": 500})),
             (report({"A": 300, "B": 450}), report({"A": 360, "B": 540})),
             (report({"A": 500, "B": 400}), report({"A": 525, "B": 400}))]
    summary = module.summarise(pairs)
    assert summary["A"]["baseline_camera_steps_per_s"] == [400, 300, 500]
    assert summary["A"]["this_tree_camera_steps_per_s"] == [440, 360, 525]
    assert math.isclose(summary["A"]["speedup_median"], 1.1)
    assert math.isclose(summary["A"]["speedup_min"], 1.05) and math.isclose(summary["A"]["speedup_max"], 1.2)
    assert math.isclose(summary["B"]["speedup_median"], 1.0) and math.isclose(summary["B"]["speedup_max"], 1.2)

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


def test_env_throughput_reports_the_env_and_its_floor_on_one_time_base():
    result = _load_benchmark().measure_task("VTWAM/WipeVase-v0", steps=6)
    for key in ("camera_steps_per_s", "no_camera_steps_per_s", "floor_steps_per_s", "camera_over_floor"):
        assert math.isfinite(result[key]) and result[key] > 0, key
    # The ratio is the same medians divided: the floor and the camera step are on one time base.
    assert math.isclose(result["camera_over_floor"], result["step_ms_camera_median"] / result["floor_ms_median"])
    assert result["n_substeps"] == 17


def test_env_throughput_floor_replays_the_step_the_env_took():
    """The floor's physics, run from the state a step started in with the controls that step set, ends in the
    state the environment reached (so the floor times the same work, not some other trajectory)."""
    import gymnasium as gym

    benchmark = _load_benchmark()
    env = gym.make("VTWAM/InsertPlug-v0")
    floor = benchmark.Floor(env)
    ends = []
    benchmark._expert_steps(env, 5, before_step=floor.remember_start,
                            on_step=lambda _: (floor.run(), ends.append((floor.replay.qpos.copy(),
                                                                         env.unwrapped.data.qpos.copy()))))
    for replayed, reached in ends:
        np.testing.assert_array_equal(replayed, reached)
    floor.close()
    env.close()


def test_env_throughput_breakdown_times_every_part_of_a_step():
    benchmark = _load_benchmark()
    result = benchmark.breakdown_task("VTWAM/WipeVase-v0", steps=6)
    assert set(result["part_ms_median"]) == set(benchmark.STEP_PARTS)
    assert all(ms > 0 for ms in result["part_ms_median"].values())
    assert result["step_ms_median"] > max(result["part_ms_median"].values())
    assert result["read_tactile_warm_ms_median"] > 0
    assert result["solve_ik_warm_ms_median"] > 0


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
    out = module.plot(results / "env_throughput.json", tmp_path / "s.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"benchmark": "expert_scores", "results": []}))
    with pytest.raises(ValueError, match="not a benchmarks/env_throughput.py report"):
        module.plot(other, tmp_path / "t.png")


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


def test_train_throughput_times_every_way_of_the_step_and_every_phase(tmp_path):
    from vtwam_policy.data import collect_demonstrations

    data = tmp_path / "WipeVase"
    collect_demonstrations("WipeVase", 1, data, disturbed_fraction=0.0, workers=1)
    benchmark = _load_benchmark("train_throughput")
    report = benchmark.main(
        ["--data", str(data), "--steps", "2", "--rounds", "1", "--batch-size", "2", "--model", "visual_patch=4"]
    )
    assert report["model_overrides"] == {"visual_patch": 4}
    assert report["latent_table"]["frames"] == int(report["latent_table"]["frames"]) > 10
    assert set(report["ways"]) == {"frames", "latents_fp32", "latents_bf16"}
    for timings in report["ways"].values():
        assert timings["steps"] == 2 and set(timings["median_ms"]) == set(benchmark.PHASES)
        assert timings["median_ms"]["forward"] > 0 and timings["windows_per_s"] > 0
    assert report["ways"]["frames"]["median_ms"]["encode"] > 0 == report["ways"]["latents_fp32"]["median_ms"]["encode"]
    ways = report["ways"]
    assert report["speedup_latents_vs_frames"] == round(ways["frames"]["step_ms"] / ways["latents_fp32"]["step_ms"], 3)
    assert report["speedup_bf16_vs_fp32"] == round(ways["latents_fp32"]["step_ms"] / ways["latents_bf16"]["step_ms"], 3)


def test_train_throughput_times_a_second_model_in_the_same_rounds(tmp_path):
    from vtwam_policy.data import collect_demonstrations

    data = tmp_path / "WipeVase"
    collect_demonstrations("WipeVase", 1, data, disturbed_fraction=0.0, workers=1)
    benchmark = _load_benchmark("train_throughput")
    report = benchmark.main(["--data", str(data), "--steps", "2", "--rounds", "1", "--batch-size", "2", "--model",
                             "visual_patch=4", "--compare", "visual_offsets=[16]"])
    assert report["compare_overrides"] == {"visual_offsets": [16]} and report["model_overrides"] == {"visual_patch": 4}
    assert set(report["ways"]) == {"frames", "latents_fp32", "latents_bf16", "compare"}
    assert report["ways"]["compare"]["steps"] == 2 and report["ways"]["compare"]["median_ms"]["encode"] == 0
    ways = report["ways"]
    assert report["speedup_compare_vs_bf16"] == round(ways["latents_bf16"]["step_ms"] / ways["compare"]["step_ms"], 3)

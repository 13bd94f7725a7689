"""The throughput benchmark's measurement runs and reports every field (no timing is asserted: speed is
measured by benchmarks/env_throughput.py itself, never by tests)."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

BENCHMARK = Path(__file__).resolve().parents[1] / "benchmarks" / "env_throughput.py"


def _load_benchmark():
    spec = importlib.util.spec_from_file_location("env_throughput", BENCHMARK)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_env_throughput_reports_env_floor_and_native_sensor_floor():
    result = _load_benchmark().measure_task("VTWAM/WipeVase-v0", steps=6)
    for key in ("camera_steps_per_s", "no_camera_steps_per_s", "floor_steps_per_s", "camera_over_floor",
                "camera_over_floor_with_native_sensors", "floor_with_native_sensors_ms_median"):
        assert math.isfinite(result[key]) and result[key] > 0, key
    # The ratio is the same two medians divided: floors and the camera step are on one time base.
    assert math.isclose(result["camera_over_floor"], result["step_ms_camera_median"] / result["floor_ms_median"])
    assert result["n_substeps"] == 17


def test_env_throughput_breakdown_times_every_part_of_a_step():
    benchmark = _load_benchmark()
    result = benchmark.breakdown_task("VTWAM/WipeVase-v0", steps=6)
    assert set(result["part_ms_median"]) == set(benchmark.STEP_PARTS)
    assert all(ms > 0 for ms in result["part_ms_median"].values())
    assert result["step_ms_median"] > max(result["part_ms_median"].values())
    assert result["read_tactile_warm_ms_median"] > 0
    assert result["solve_ik_warm_ms_median"] > 0 and result["solve_ik_in_step_ms_median"] > 0


def test_cold_numpy_calls_reports_every_call_under_every_condition():
    spec = importlib.util.spec_from_file_location("cold_numpy_calls", BENCHMARK.parent / "cold_numpy_calls.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    result = module.measure(rounds=3)
    names = [name for name, _ in module._calls()]
    assert set(result) == {"after_render", "after_physics", "after_sleep", "back_to_back"}
    for condition in result.values():
        assert list(condition["per_call_us_median"]) == names
        assert all(us > 0 for us in condition["per_call_us_median"].values())

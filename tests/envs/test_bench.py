"""The benchmark keys exist and are positive (a tiny vector env keeps this fast)."""

from __future__ import annotations

import math

from envs import bench


def test_bench_keys(monkeypatch):
    monkeypatch.setattr(bench, "VECTOR_ENVS", 4)
    keys = bench.bench_keys(quick=True)
    for name in (
        "env_step_us",
        "pendulum_step_us",
        "env_step_ratio_vs_pendulum",
        "vector_env_steps_per_s",
    ):
        assert math.isfinite(keys[name]) and keys[name] > 0, name
    assert keys["env_step_ratio_vs_pendulum"] == keys["env_step_us"] / keys["pendulum_step_us"]

"""The environment's speed keys (`envs.bench.bench_keys`): their structure, positivity and
units, and where each is measured: FlexPPM against Pendulum in this process, window by
window, and the vector env in a fresh process (a tiny vector env keeps this fast). No
timing is compared with another: the machines are shared and noisy."""

from __future__ import annotations

import math

from envs import bench

KEYS = {
    "env_step_us",
    "pendulum_step_us",
    "env_step_ratio_vs_pendulum",
    "vector_env_steps_per_s",
    "vector_env_steps_per_s_runs",
    "vector_env_num_envs",
    "env_dtype",
}


def test_bench_keys(monkeypatch):
    monkeypatch.setattr(bench, "VECTOR_ENVS", 4)
    timed, vector = [], []
    step_us, in_process = bench._step_us, bench._vector_in_process

    def timing(loops, window, rounds):
        result = step_us(loops, window, rounds)
        timed.append(([loop.env.spec.id for loop in loops], result))
        return result

    def fresh(num_envs, window, rounds):
        result = in_process(num_envs, window, rounds)
        vector.append((num_envs, result))
        return result

    monkeypatch.setattr(bench, "_step_us", timing)
    monkeypatch.setattr(bench, "_vector_in_process", fresh)
    keys = bench.bench_keys(quick=True)

    assert set(keys) == KEYS
    assert keys["env_dtype"] == "float64"  # tests/conftest.py enables x64
    for name in ("env_step_us", "pendulum_step_us", "env_step_ratio_vs_pendulum",
                 "vector_env_steps_per_s"):  # fmt: skip
        assert isinstance(keys[name], float) and math.isfinite(keys[name]), name
        assert keys[name] > 0, name
    # The ratio's two timings: one interleaved measurement of both loops in this process,
    # FlexPPM-v1 (the default `make`) and its baseline Pendulum-v1.
    [(loops, result)] = timed
    assert loops == ["flexjax/FlexPPM-v1", "Pendulum-v1"]
    assert [keys["env_step_us"], keys["pendulum_step_us"]] == result
    # The vector figure: one fresh process in quick mode, of the env count it reports.
    assert vector == [(4, keys["vector_env_steps_per_s"])]
    assert keys["vector_env_steps_per_s_runs"] == [keys["vector_env_steps_per_s"]]
    assert keys["vector_env_num_envs"] == 4
    # Units, decades wide (no speed is asserted): a Gymnasium step, Pendulum's included,
    # costs more than 1 µs of Python and less than 10 ms (µs, not s or ns); FlexPPM's step
    # less than a second; 4 envs stepped at least once a second, at most once a µs.
    assert 1 < keys["pendulum_step_us"] < 1e4
    assert 1 < keys["env_step_us"] < 1e6
    assert 4 < keys["vector_env_steps_per_s"] < 4e6

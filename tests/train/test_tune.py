"""`python -m train.tune --quick`: its files (gains, JSON table, loss curve), the tuned
gains loaded by `flexjax.simulate --gains`, and the benchmark keys."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("optax")
pytest.importorskip("matplotlib")
pytest.importorskip("tqdm")

import jax  # noqa: E402

from flexjax import simulate  # noqa: E402
from flexjax.bench import compiled_memory_mb, fresh_python  # noqa: E402
from flexjax.gains_file import load_gains  # noqa: E402
from flexjax.metrics import METRIC_KEYS  # noqa: E402
from flexjax.trace import load_trace  # noqa: E402
from flexjax.tuning import EMCTuning, make_loss  # noqa: E402
from train import tune as tune_command
from train.learners import emc as tune
from train.learners import speed


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("tune")
    gains, table = out / "gains.json", out / "held_out.json"
    assert (
        tune_command.main(["--quick", "--out", str(gains), "--json", str(table), "--no-progress"])
        == 0
    )
    return out, gains, json.loads(table.read_text())


def test_files_are_written(run):
    out, gains, _ = run
    png = (out / "loss_curve.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    text = (out / "table.md").read_text()
    assert "| metric | paper_emc | imsc | tuned_emc |" in text
    for key in METRIC_KEYS:
        assert f"`{key}`" in text
    assert gains.exists() and not list(out.glob(".*.tmp"))


def test_json_table(run):
    _, _, payload = run
    held_out = payload["held_out"]
    assert set(held_out) == set(tune.CONTROLLER_NAMES)
    for name, row in held_out.items():
        for key in ("loss", *METRIC_KEYS):
            assert isinstance(row[key], float) and math.isfinite(row[key]), (name, key)
        assert row["n_diverged"] == 0
    # The quick run already beats its starting point on the held-out members.
    assert held_out["tuned_emc"]["loss"] < held_out["paper_emc"]["loss"]


def test_gains_file_records_the_run(run, constants):
    _, gains, payload = run
    loaded = load_gains(gains, constants, r_ctrl=3)
    config = loaded.configuration
    assert loaded.name == "tuned_emc" and loaded.velocity == "ideal"
    # The sampler's three splits with the run's seed, disjoint by content.
    assert config["seed"] == 0 and config["splits"] == ["train", "validation", "test"]
    hashes = config["trajectory_hashes"]
    quick = tune.PROFILES["quick"]
    sizes = {k: len(v) for k, v in hashes.items()}
    assert sizes == {
        "train": quick.train_scenarios,
        "validation": quick.validation_scenarios,
        "test": quick.test_scenarios,
    }
    for a, b in (("train", "validation"), ("train", "test"), ("validation", "test")):
        assert not set(hashes[a]) & set(hashes[b]), (a, b)
    assert config["velocity"] == "ideal" and config["dtype"] == "float64"
    # MODEL.md §5's plant spread.
    assert config["plant_spread"] == {
        "frequency": 0.05, "damping": 0.2, "sensor_gain": 0.1, "actuator_gain": 0.1,
    }  # fmt: skip
    assert (
        config["result"]["held_out"]["tuned_emc"]["loss"]
        == payload["held_out"]["tuned_emc"]["loss"]
    )
    ratios = np.asarray(loaded.parametrisation["ratios"])
    np.testing.assert_allclose(
        loaded.g_q, np.asarray(loaded.parametrisation["mode1_g_q"])[:, None] * ratios
    )


def test_simulate_loads_the_gains(run, tmp_path):
    _, gains, _ = run
    trace_path = tmp_path / "trace.npz"
    assert (
        simulate.main(["--gains", str(gains), "--duration", "0.05", "--out", str(trace_path)]) == 0
    )
    trace = load_trace(trace_path)
    controller = trace["meta"]["controller"]
    assert controller["gains_file"] == str(gains)
    np.testing.assert_array_equal(controller["g_q"], load_gains(gains).g_q)
    assert np.abs(trace["v_act"]).max() > 0
    assert "q_hat" in trace


def test_simulate_refuses_gains_of_another_plant(run, tmp_path, capsys):
    _, gains, _ = run
    out = str(tmp_path / "trace.npz")
    assert simulate.main(["--gains", str(gains), "--rsim", "4", "--out", out]) == 2
    assert "r_sim" in capsys.readouterr().err
    assert simulate.main(["--gains", str(gains), "--controller", "ppf", "--out", out]) == 2


def _state_and_argument_bytes(horizon_s: float, batch: int) -> tuple[int, int, int]:
    """(bytes of one plant state of the batch, bytes of the value-and-grad's arguments,
    plant steps) of the benchmark's problem, from its arrays (not from XLA)."""
    robust, gains = speed._bench_problem(horizon_s, batch)
    x = EMCTuning().init(gains)
    state = sum(np.asarray(leaf).nbytes for leaf in jax.tree.leaves(robust.initial_state))
    arguments = sum(np.asarray(leaf).nbytes for leaf in jax.tree.leaves((x, robust)))
    return state, arguments, robust.drive.dq.shape[0]


def test_bench_keys(monkeypatch):
    """`bench_keys(quick=True)` on a problem 10 times shorter with 8 members (the real
    sizes are `python -m train.bench --quick`'s, run once by .ci/run): each ratio key
    comes from one call that timed the forward pass and the value-and-grad on the same
    batch; the memory key is the compiled value-and-grad's at the long horizon, within
    what it must hold and what checkpointing saves."""
    measured, timings = [], []
    grad_over_forward, best_time = speed._grad_over_forward, speed.best_time

    def timed(fn, *args, repeats):
        seconds = best_time(fn, *args, repeats=repeats)
        timings[-1].append((fn, args, repeats, seconds))
        return seconds

    def smaller(horizon_s, batch, checkpoint_every, repeats):
        timings.append([])
        result = grad_over_forward(horizon_s / 10, 8, checkpoint_every, repeats)
        measured.append(((horizon_s, batch, checkpoint_every, repeats), result))
        return result

    monkeypatch.setattr(speed, "_grad_over_forward", smaller)
    monkeypatch.setattr(speed, "best_time", timed)
    keys = speed.bench_keys(quick=True)

    # What the quick profile declares and measures: 1 s and 2 s at batch 64, best of 1,
    # the tuner's checkpointing; no subprocess in quick mode.
    checkpoint = tune.PROFILES["default"].checkpoint_every
    assert [call for call, _ in measured] == [(1.0, 64, checkpoint, 1), (2.0, 64, checkpoint, 1)]
    assert keys["tune_batch_size"] == 64 and keys["tune_long_horizon_s"] == 2.0
    assert keys["tune_checkpoint_every"] == checkpoint and keys["tune_dtype"] == "float64"
    assert keys["tune_peak_rss_mb"] is None and keys["tune_peak_rss_method"] is None
    assert "memory analysis" in keys["tune_peak_mem_method"]
    suffixes = {"": measured[0][1], "_10s": measured[1][1]}
    for suffix, result in suffixes.items():
        (forward, args, _, t_forward), (both, args_both, _, t_both) = timings.pop(0)
        # One batch (the same argument objects), two programs.
        assert all(a is b for a, b in zip(args, args_both, strict=True)) and both is not forward
        assert keys[f"tune_forward{suffix}_s"] == t_forward > 0
        assert keys[f"tune_value_and_grad{suffix}_s"] == t_both > 0
        ratio = keys[f"tune_grad_over_forward{suffix}"]
        assert ratio == result["ratio"] and math.isfinite(ratio) and ratio > 0
    # Memory (XLA's analysis: deterministic, not a timing). The long horizon holds more
    # than the short one; at least its inputs and one plant state per checkpointed chunk
    # (what reverse mode keeps between chunks), at most its inputs and the plant state at
    # every sample, the least that reverse mode without checkpoints would hold
    # (measured: 1.35 MB against 0.60–4.19 MB here; 9.56 MB without checkpoints).
    short, long = (result["mem_mb"] for result in suffixes.values())
    assert keys["tune_peak_mem_mb"] == long > short
    state, arguments, n_samples = _state_and_argument_bytes(0.2, 8)
    assert arguments + n_samples // checkpoint * state <= long * 2**20
    assert long * 2**20 <= arguments + n_samples * state


def test_peak_rss_subprocess():
    """The peak RSS of a fresh Python running one value-and-grad exceeds that of a fresh
    Python that only builds the same batch (measured the same way) by at least the
    compiled value-and-grad's memory: the figure holds the run, not only the interpreter
    and JAX. No upper bound: the rest is XLA's compiler and runtime, with no independent
    estimate to hold it to."""
    rss = speed._peak_rss_subprocess(0.1, 8, 50)
    baseline = float(
        fresh_python(
            "import jax; jax.config.update('jax_enable_x64', True)\n"
            f"from {speed.__name__} import _bench_problem\n"
            "robust, gains = _bench_problem(0.1, 8)\n"
            "import re\n"
            "print(int(re.search(r'VmHWM:\\s+(\\d+) kB', open('/proc/self/status').read())"
            ".group(1)) / 1024)\n",
            "baseline subprocess",
        )
    )
    robust, gains = speed._bench_problem(0.1, 8)
    parametrisation = EMCTuning()
    both = jax.jit(jax.value_and_grad(make_loss(parametrisation, gains, checkpoint_every=50)))
    compiled = both.lower(parametrisation.init(gains), robust).compile()
    assert rss >= baseline + compiled_memory_mb(compiled)


def test_devices_flag_works_after_jax_is_imported():
    """train.tune imports jax at module level; --devices still takes effect, because XLA
    reads its flags when the backend starts, not at import."""
    code = (
        "import os; os.environ.pop('XLA_FLAGS', None)\n"
        "from train import tune\n"
        "tune._force_host_devices(2)\n"
        "mesh = tune._mesh(2)\n"
        "print(mesh.size, mesh.axis_names)\n"
    )
    root = Path(__file__).resolve().parents[2]
    run = subprocess.run(
        [sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=120
    )
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == ["2", "('batch',)"]


def test_devices_flag_too_late_is_an_error(monkeypatch, tmp_path, capsys):
    """In a process whose JAX already runs, --devices N with another count is refused."""
    import jax

    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))  # restored afterwards
    wanted = len(jax.devices()) + 1
    out = str(tmp_path / "gains.json")
    assert (
        tune_command.main(["--quick", "--devices", str(wanted), "--out", out, "--no-progress"]) == 2
    )
    assert f"--devices {wanted}: JAX runs with" in capsys.readouterr().err
    assert tune_command.main(["--quick", "--devices", "-1", "--out", out]) == 2


def test_sharded_sets_must_divide():
    quick = tune.PROFILES["quick"]  # 4 training members, 2 validation
    tune_command._check_divisible(quick, 2)
    with pytest.raises(ValueError, match="training batch of 4 members is not a multiple of the 3"):
        tune_command._check_divisible(quick, 3)
    with pytest.raises(ValueError, match="validation batch of 2 members .* of the 4 devices"):
        tune_command._check_divisible(quick, 4)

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

from flexjax import simulate  # noqa: E402
from flexjax.gains_file import load_gains  # noqa: E402
from flexjax.metrics import METRIC_KEYS  # noqa: E402
from flexjax.trace import load_trace  # noqa: E402
from train import tune as tune_command
from train.learners import emc as tune
from train.learners import speed


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("tune")
    gains, table = out / "gains.json", out / "held_out.json"
    assert tune_command.main(["--quick", "--out", str(gains), "--json", str(table), "--no-progress"]) == 0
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


def test_bench_keys(monkeypatch):
    small = speed._grad_over_forward(0.01, 4, 50, repeats=1)
    assert small["ratio"] > 0 and small["mem_mb"] > 0 and small["forward_s"] > 0
    calls = []

    def fake(horizon_s, batch, checkpoint_every, repeats):
        calls.append((horizon_s, batch, checkpoint_every, repeats))
        return {"ratio": 2.0, "forward_s": 1.0, "both_s": 2.0, "mem_mb": 100.0}

    monkeypatch.setattr(tune, "_grad_over_forward", fake)
    monkeypatch.setattr(tune, "_peak_rss_subprocess", lambda *a: 500.0)
    keys = speed.bench_keys()
    assert calls == [(1.0, 256, 50, 3), (10.0, 256, 50, 3)]
    for key in ("tune_grad_over_forward", "tune_grad_over_forward_10s", "tune_peak_mem_mb"):
        assert keys[key] == pytest.approx({"tune_peak_mem_mb": 100.0}.get(key, 2.0))
    assert "memory analysis" in keys["tune_peak_mem_method"]
    assert keys["tune_peak_rss_mb"] == 500.0 and "subprocess" in keys["tune_peak_rss_method"]


def test_peak_rss_subprocess():
    assert 50 < speed._peak_rss_subprocess(0.01, 2, 50) < 4000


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
    assert tune_command.main(["--quick", "--devices", str(wanted), "--out", out, "--no-progress"]) == 2
    assert f"--devices {wanted}: JAX runs with" in capsys.readouterr().err
    assert tune_command.main(["--quick", "--devices", "-1", "--out", out]) == 2


def test_sharded_sets_must_divide():
    quick = tune.PROFILES["quick"]  # 4 training members, 2 validation
    tune_command._check_divisible(quick, 2)
    with pytest.raises(ValueError, match="training batch of 4 members is not a multiple of the 3"):
        tune_command._check_divisible(quick, 3)
    with pytest.raises(ValueError, match="validation batch of 2 members .* of the 4 devices"):
        tune_command._check_divisible(quick, 4)

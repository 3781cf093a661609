"""train.sweep: a killed sweep resumes and ends with the CSV of an uninterrupted run."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SMALL = [
    "--weightings", "1e-3,3.39e-3", "--saturations", "25,150",
    "--frequency-errors=-0.05,0,0.05", "--chunk", "4", "--n-rev", "1", "--rest", "0.05",
    "--devices", "2", "--quiet",
]  # fmt: skip


def _sweep(out: Path, *extra: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    return subprocess.run(
        [sys.executable, "-m", "train.sweep", "--out", str(out), *SMALL, *extra],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> str:
    out = tmp_path_factory.mktemp("sweep") / "full.csv"
    run = _sweep(out)
    assert run.returncode == 0, run.stderr
    return out.read_text()


def test_uninterrupted_sweep_has_every_point(uninterrupted):
    """12 grid points (2 λ × 2 saturations × 3 frequency errors), none diverged, finite."""
    lines = uninterrupted.splitlines()
    assert lines[0].startswith("# ")
    rows = [line.split(",") for line in lines[2:]]
    header = lines[1].split(",")
    assert len(rows) == 12
    assert [int(r[header.index("point")]) for r in rows] == list(range(12))
    for r in rows:
        assert r[header.index("diverged")] == "0"
        assert float(r[header.index("loss")]) > 0
        assert float(r[header.index("v_peak")]) <= float(r[header.index("v_saturation")]) + 1e-9


def test_killed_sweep_resumes_to_the_same_csv(uninterrupted, tmp_path):
    """SIGKILL after 1 of 3 chunks; the rerun skips it and the file equals the full run."""
    out = tmp_path / "resumed.csv"
    killed = _sweep(out, "--stop-after-chunks", "1")
    assert killed.returncode == -9
    partial = out.read_text().splitlines()
    assert len(partial) == 2 + 4  # header lines + the first chunk
    resumed = _sweep(out)
    assert resumed.returncode == 0, resumed.stderr
    assert out.read_text() == uninterrupted


def test_cut_last_line_is_recomputed(uninterrupted, tmp_path):
    """A file cut in the middle of a row (a kill during a write) loses that chunk only."""
    out = tmp_path / "cut.csv"
    text = uninterrupted
    cut = text.index("\n", len(text) // 2) - 5  # inside a row of the second chunk
    out.write_text(text[:cut])
    resumed = _sweep(out)
    assert resumed.returncode == 0, resumed.stderr
    assert out.read_text() == uninterrupted


def test_other_settings_are_refused(uninterrupted, tmp_path):
    out = tmp_path / "other.csv"
    out.write_text(uninterrupted)
    refused = _sweep(out, "--seed", "3")
    assert refused.returncode != 0
    assert "other settings" in refused.stderr

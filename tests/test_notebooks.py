"""Every notebook runs top to bottom in quick mode (FLEXJAX_QUICK=1), as CI requires.

A notebook whose quick mode makes a run that the tests make too, at the same size, is
handed the test session's run instead (the fixtures of tests/conftest.py), through the
environment variable it reads: it checks that the run is of its own profile and seed,
shows it, and executes every cell as without it. 01's `train.reproduce --quick` and 03's
quick PPO run (a seed reproduces a run bitwise: tests/train/test_rl.py) are shared so;
02's tuning (a smaller profile of its own) and 04's short rollouts are made by nothing
else and run in the notebook.
"""

import os
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))

# notebook → (the variable it reads, the session fixture, the path in the fixture's value)
SHARED = {
    "01_paper_reproduction": ("FLEXJAX_REPRODUCTION", "quick_reproduction", lambda v: v[0]),
    "03_rl_benchmark": ("FLEXJAX_PPO_RUN", "quick_ppo", lambda v: v),
}


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs_in_quick_mode(path, monkeypatch, request):
    monkeypatch.setenv("FLEXJAX_QUICK", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    # The kernel runs in notebooks/; the checkout's `envs` and `train` are importable from
    # its top (an install holds them as flexjax.envs and flexjax.train only), as in pytest.
    inherited = os.environ.get("PYTHONPATH")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(ROOT), inherited])))
    for variable, _, _ in SHARED.values():  # none from the caller's environment
        monkeypatch.delenv(variable, raising=False)
    if path.stem in SHARED:
        variable, fixture, where = SHARED[path.stem]
        monkeypatch.setenv(variable, str(where(request.getfixturevalue(fixture))))
    notebook = nbformat.read(path, as_version=4)
    assert all(not cell.get("outputs") for cell in notebook.cells if cell.cell_type == "code"), (
        f"{path.name} is committed with outputs; strip them"
    )
    client = nbclient.NotebookClient(
        notebook,
        timeout=600,
        kernel_name="python3",
        resources={"metadata": {"path": str(path.parent)}},
    )
    client.execute()
    errors = [
        output
        for cell in notebook.cells
        if cell.cell_type == "code"
        for output in cell.get("outputs", [])
        if output.get("output_type") == "error"
    ]
    assert not errors, errors

"""The wheel installs one top-level name, `flexjax` (the checkout's envs/ as `flexjax.envs`,
train/ as `flexjax.train`, pyproject.toml's package-dir), with every module and the
committed benchmark sets; installed outside any checkout, it registers the environments,
scores a controller on the quick test set and runs its entry points, and the generic
names `envs` and `train` are not importable there.

The wheel is built offline from a copy of the sources (`pip wheel --no-build-isolation`,
with this environment's setuptools: the `dev` extra's `setuptools>=70.1`), so that the
checkout gets no build/ or egg-info; it is installed with `pip install --target` into a
temporary folder and run by this interpreter with `-S` (no site: no .pth file, so no
editable install of the checkout) and `-P`, from a temporary working directory, with that
folder and this interpreter's other sys.path entries (its dependencies) on PYTHONPATH:
the checkout's root and its packages are on none of them.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import shutil
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
# Checkout folder → its name in the wheel.
PACKAGES = {"flexjax": "flexjax", "envs": "flexjax/envs", "train": "flexjax/train"}
SETS = sorted(p.name for p in (ROOT / "train" / "benchmark_sets").glob("*.json"))


def _setuptools_builds_wheels() -> bool:
    try:
        version = importlib.metadata.version("setuptools")
    except importlib.metadata.PackageNotFoundError:
        return False
    major, minor = (int(part) for part in version.split(".")[:2])
    return (major, minor) >= (70, 1)  # bdist_wheel without the `wheel` package


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    if not _setuptools_builds_wheels():
        pytest.skip("needs setuptools>=70.1 (the dev extra) to build the wheel offline")
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    for name in PACKAGES:
        shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    dist = tmp / "dist"
    _pip("wheel", "--no-build-isolation", "-w", str(dist), str(src), cwd=tmp)
    (path,) = dist.glob("flexjax-*.whl")
    return path


@pytest.fixture(scope="module")
def site(wheel, tmp_path_factory) -> Path:
    """The folder the wheel is installed into."""
    target = tmp_path_factory.mktemp("site")
    _pip("install", "--no-compile", "--target", str(target), str(wheel), cwd=target)
    return target


def _pip(command: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    """`pip command` of this interpreter, offline, without dependencies."""
    return _check(
        [sys.executable, "-m", "pip", command, "-q", "--no-deps", "--no-index", *args], cwd=cwd
    )


def _check(cmd: list[str], **kwargs) -> subprocess.CompletedProcess:
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, **kwargs)
    assert out.returncode == 0, f"{cmd} failed ({out.returncode}):\n{out.stdout}\n{out.stderr}"
    return out


def _outside(site: Path, tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    """`python -S -P *args` from `tmp_path`, seeing `site` and this interpreter's
    dependencies, not the checkout."""
    root = str(ROOT)
    checkout = [ROOT / name for name in (*PACKAGES, "tests")]
    deps = [
        p
        for p in sys.path
        if p
        and os.path.isdir(p)
        and Path(p).resolve() != ROOT
        and not any(Path(p).resolve().is_relative_to(folder) for folder in checkout)
    ]
    assert root not in deps
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    env["PYTHONPATH"] = os.pathsep.join([str(site), *deps])
    return _check([sys.executable, "-S", "-P", *args], cwd=tmp_path, env=env)


def _files(folder: Path) -> dict[str, float]:
    return {
        str(p.relative_to(folder)): p.stat().st_mtime
        for p in folder.rglob("*")
        if p.is_file() and "__pycache__" not in p.parts
    }


def test_the_wheel_holds_flexjax_only_with_every_module_and_the_benchmark_sets(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    top = {name.split("/")[0] for name in names}
    dist_info = {t for t in top if t.endswith(".dist-info")}
    assert len(dist_info) == 1 and top - dist_info == {"flexjax"}, sorted(top)
    modules = {
        f"{PACKAGES[package]}/{path.relative_to(ROOT / package).as_posix()}"
        for package in PACKAGES
        for path in (ROOT / package).rglob("*.py")
    }
    assert modules == {name for name in names if name.endswith(".py")}
    assert SETS and all(f"flexjax/train/benchmark_sets/{name}" in names for name in SETS)


SCRIPT = textwrap.dedent(
    """
    import importlib.util, json, sys
    from pathlib import Path

    site = Path(sys.argv[1])
    import flexjax

    assert Path(flexjax.__file__).is_relative_to(site), flexjax.__file__
    assert importlib.util.find_spec("envs") is None, importlib.util.find_spec("envs")
    assert importlib.util.find_spec("train") is None, importlib.util.find_spec("train")

    import jax

    jax.config.update("jax_enable_x64", True)
    import gymnasium
    import numpy as np

    import flexjax.envs

    env = gymnasium.make("flexjax/FlexPPM-v1")
    obs, _ = env.reset(seed=0)
    obs, reward, terminated, truncated, _ = env.step(np.zeros(env.action_space.shape, np.float32))
    assert obs.shape == env.observation_space.shape and np.isfinite(reward)
    assert not (terminated or truncated)

    from flexjax.control import no_control
    from flexjax.train.benchmark.score import score
    from flexjax.train.harness import Classical

    table = score(Classical(no_control), quick=True, name="none")
    ours = [m for m in sys.modules if m.split(".")[0] in ("flexjax", "envs", "train")]
    print(json.dumps({
        "flexjax": str(Path(flexjax.__file__).relative_to(site)),
        "entry_point": env.spec.entry_point,
        "vector_entry_point": env.spec.vector_entry_point,
        "step": [list(obs.shape), float(reward)],
        "rows": [[r.set_name, r.n, r.score, r.diverged] for r in table.rows],
        "top_level_modules": sorted({m.split(".")[0] for m in ours}),
        "outside_site": sorted(
            m for m in ours
            if getattr(sys.modules[m], "__file__", None)
            and not Path(sys.modules[m].__file__).is_relative_to(site)
        ),
    }))
    """
)


def test_an_installed_copy_makes_the_env_and_scores_a_controller(site, tmp_path):
    before = _files(site)
    out = _outside(site, tmp_path, "-c", SCRIPT, str(site))
    print(out.stdout)
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["entry_point"] == "flexjax.envs.flex_ppm:FlexPPMEnv"
    assert report["vector_entry_point"] == "flexjax.envs.vector:FlexPPMVectorEnv"
    sets = ["paper_circle", "random_smooth", "point_to_point", "perturbed"]
    assert [row[0] for row in report["rows"]] == sets
    assert all(row[3] is None and row[2] == pytest.approx(1, abs=1e-9) for row in report["rows"])
    assert report["top_level_modules"] == ["flexjax"] and report["outside_site"] == []
    assert _files(site) == before  # nothing written into the installed package


@pytest.mark.parametrize("module", ["flexjax.train.score", "flexjax.train.benchmark"])
def test_the_installed_entry_points_run(site, tmp_path, module):
    out = _outside(site, tmp_path, "-m", module, "--help")
    assert out.stdout.startswith(f"usage: python -m {module} "), out.stdout

"""The λ × saturation × frequency-error sweep of paper EMC on the paper circle
(`python -m train.sweep`): the settings recorded in the CSV's first line, which chunks a
resumed run has done, the batched evaluator, and one CSV row per point."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import flexjax
from flexjax.control import emc_gains, modal_feedback
from flexjax.metrics import find_divergence
from flexjax.params import PlantParams
from flexjax.plant import patch_deflection
from flexjax.presets import PAPER_RATIOS
from flexjax.rollout import rollout_batch


def evaluator(n_rev: int, rest: float, mesh: Any) -> tuple[Callable, np.ndarray, np.ndarray, float]:
    """(run, t (N_c,), moving (N_c,), T): `run(λ (C,), V_sat (C,), ε (C,))` the jitted
    records of a chunk of C points of the paper circle with `n_rev` revolutions and `rest`
    s of rest (paper EMC designed on the nominal plant, the plant's ω scaled by 1 + ε),
    sharded over `mesh`; the control samples' times, which of them lie in the motion, and
    the control period."""
    params = PlantParams()
    nominal = flexjax.model_constants(params)
    trajectory = flexjax.PaperCircle(n_rev=n_rev, rest=rest)
    scenario = flexjax.sample_motion(trajectory, params.geometry, params.dt, params.substeps)
    ratios = jnp.asarray(PAPER_RATIOS)
    # The plants differ from the nominal one in ω and the amplifier limit only.
    plant_axes = jax.tree.map(lambda _: None, nominal).replace(omega=0, v_saturation=0)

    def record(constants, sample):
        w = patch_deflection(constants, sample.state.q)
        return {
            "probe": jnp.einsum("lr,lr->l", constants.probe_shapes, sample.state.q),
            "w_max": jnp.max(jnp.abs(w)),
            "v_sq": jnp.sum(sample.v_act**2),
            "v_max": jnp.max(jnp.abs(sample.v_act)),
            "cost": sample.cost,  # the period's cost (the default objective)
            "finite": jnp.all(jnp.isfinite(sample.state.q))
            & jnp.all(jnp.isfinite(sample.state.q_dot)),
        }

    def evaluate(weighting, saturation, error):
        # The controller is designed on the nominal plant; the plant's frequencies are off.
        gains = jax.vmap(lambda lam: emc_gains(nominal, ratios, weighting=lam))(weighting)
        plants = nominal.replace(
            omega=nominal.omega * (1 + error)[:, None, None],
            v_saturation=saturation.astype(nominal.omega.dtype),
        )
        # Rigid forcing depends on the plant's modes: integrate it per perturbed plant.
        drives = jax.vmap(flexjax.rigid_drive, in_axes=(None, plant_axes))(scenario, plants)
        in_axes = {"constants": plant_axes, "drive": 0, "controller_params": 0}
        return rollout_batch(
            plants, drives, modal_feedback, gains, None, None, record, in_axes=in_axes,
            mesh=mesh,
        ).recorded  # fmt: skip

    run = jax.jit(evaluate)
    t = np.asarray(scenario.t_samples[:-1])
    return run, t, t < trajectory.motion_time, params.control_period


def chunk_rows(
    out: dict[str, np.ndarray], chunk: list[tuple[float, float, float]], first: int,
    index: int, t: np.ndarray, moving: np.ndarray, period: float,
) -> list[dict[str, Any]]:  # fmt: skip
    """One CSV row per point of chunk `index` (its first point's number `first`) from the
    evaluator's records `out`."""
    rows = []
    for j in range(len(chunk)):
        w = out["probe"][j]  # (N_c, 3) m
        bad_t = find_divergence(
            t, out["w_max"][j][:, None], np.where(out["finite"][j], 0.0, np.nan)
        )
        diverged = bad_t is not None
        rows.append({
            "point": first + j,
            "chunk": index,
            "weighting": chunk[j][0],
            "v_saturation": chunk[j][1],
            "frequency_error": chunk[j][2],
            "loss": None if diverged else float(out["cost"][j].sum()),
            "rms_motion_mm": None if diverged else 1e3 * float(np.sqrt(np.mean(w[moving] ** 2, axis=0)).mean()),
            "rms_residual_mm": None if diverged else 1e3 * float(np.sqrt(np.mean(w[~moving] ** 2, axis=0)).mean()),
            "peak_residual_mm": None if diverged else 1e3 * float(np.abs(w[~moving]).max()),
            "v_peak": None if diverged else float(out["v_max"][j].max()),
            "v_rms": None if diverged else float(np.sqrt(out["v_sq"][j].mean() / 9)),
            "control_energy": None if diverged else float(out["v_sq"][j].sum() * period),
            "diverged": int(diverged),
            "diverged_at_s": bad_t,
        })  # fmt: skip
    return rows

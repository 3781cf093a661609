"""The sweep over efforts: a member's front (cached) and the floor of a set (MODEL.md §7).

A member's front is its QP (`flexjax.bound.qp`) solved at the efforts e_k
(`MemberQP.front`), read from or written to the disk cache (`flexjax.bound.cache`) by
`bound_front`.

The floor of a set. Sweep point k puts member i at the effort e_ik = μ_k loss_vib_none,i
/ n_i (`set_efforts`): minimising loss_vib_i + e_ik ΣV_i² for every member minimises the
set's mean score + μ_k × its pooled mean square (mean_i v_rms_i²). The certified lower
bounds of the members then give, for any box-feasible voltages of pooled budget b, a
mean score ≥ lower_k − μ_k b² with lower_k = mean_i lower_ik / loss_vib_none,i
(`set_floor`, `SetFloor.floor_at`), the supporting lines of the set's front.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

from flexjax.bound.cache import front_path, load_front, member_key, save_front
from flexjax.bound.qp import N_LINKS, Front, MemberQP, as_efforts, quadratic, replay_loss_vib
from flexjax.constants import ModelConstants
from flexjax.drive import Drive
from flexjax.objective import DEFAULT_WEIGHTS, ObjectiveWeights
from flexjax.plant import PlantState

__all__ = ["SetFloor", "bound_front", "bound_set", "set_efforts", "set_floor"]


def bound_front(
    constants: ModelConstants,
    drive: Drive,
    initial_state: PlantState | None,
    efforts: Sequence[float],
    weights: ObjectiveWeights = DEFAULT_WEIGHTS,
    cache_dir: str | os.PathLike | None = None,
    *,
    v_saturation: float | None = None,
    box: bool = True,
    qp: MemberQP | None = None,
) -> Front:
    """The member's front: the bound at every effort e_k (`MemberQP.front`), cached.

    Args:
        constants, drive, initial_state, weights: the member (`quadratic`).
        efforts: (K,) effort weights e_k > 0 (1/V²) on ΣV².
        cache_dir: a folder for the disk cache (`flexjax.bound.cache`; None: no cache).
            A front is read back only if every member array, the efforts, the weights
            and V_sat match.
        v_saturation: the box (V; None: `constants.v_saturation`). The rollout clips at
            `constants.v_saturation`: a larger box gives voltages that do not replay.
        box: enforce |V| ≤ V_sat (False: the unconstrained optimum at every e, which
            lower-bounds the boxed one but may exceed V_sat).
        qp: the member's `quadratic` when already built (it must be of these inputs).

    Returns a `Front`: per e_k loss_vib, ΣV², v_rms, v_peak, the voltages (K, N_c, 3, m),
    the certified `lower` bound and the KKT residual; `floor_at(budget)`.
    """
    path = None
    if cache_dir is not None:
        key = member_key(constants, drive, initial_state, efforts, weights, v_saturation, box)
        path = front_path(cache_dir, key)
        cached = load_front(path)
        if cached is not None:
            return cached
    qp = quadratic(constants, drive, initial_state, weights) if qp is None else qp
    front = qp.front(efforts, v_saturation=v_saturation, box=box)
    if path is not None:
        save_front(path, front)
    return front


@dataclasses.dataclass(frozen=True, eq=False)
class SetFloor:
    """The floor of a set's mean score against its pooled budget (module docstring).

    Sweep point k: each member i at effort e_ik = μ_k loss_vib_none,i / n_i
    (`set_efforts`); score = mean_i loss_vib_ik / loss_vib_none,i; budget = the pooled
    v_rms, sqrt(mean_i v_rms_ik²); lower = mean_i lower_ik / loss_vib_none,i, so that any
    set of box-feasible voltages with pooled budget b has a mean score ≥ lower_k − μ_k b².
    """

    multipliers: np.ndarray  # (K,) μ_k, 1/V² (on the pooled mean square b²)
    score: np.ndarray  # (K,)
    budget: np.ndarray  # (K,) pooled v_rms, V
    lower: np.ndarray  # (K,)
    v_peak: np.ndarray  # (K,) max over the members, V

    def floor_at(self, budget) -> np.ndarray | float:
        """The certified floor of the mean score at pooled budget `budget` (V, any shape):
        max(0, max_k (lower_k − μ_k b²))."""
        b = np.asarray(budget, dtype=np.float64)
        out = np.maximum(0.0, np.max(self.lower - self.multipliers * b[..., None] ** 2, axis=-1))
        return float(out) if out.ndim == 0 else out


def set_efforts(multipliers, loss_vib_none, n_values) -> np.ndarray:
    """Member efforts (B, K) of the set sweep: e_ik = μ_k loss_vib_none,i / n_i.

    Minimising loss_vib_i + e_ik ΣV_i² for every member minimises the set's
    mean score + μ_k × pooled mean square (mean_i v_rms_i²). For members of one
    duration (n_i = n) these are MODEL.md §7's weights e·loss_vib_none,i with e = μ/n.
    """
    mu = as_efforts(multipliers)
    none = np.asarray(loss_vib_none, dtype=np.float64).reshape(-1)
    n = np.broadcast_to(np.asarray(n_values, dtype=np.float64), none.shape)
    if not np.all(np.isfinite(none) & (none > 0)):
        raise ValueError(f"loss_vib_none must be finite and > 0, got {loss_vib_none!r}")
    return mu[None, :] * (none / n)[:, None]


def set_floor(fronts: Sequence[Front], loss_vib_none=None) -> SetFloor:
    """The set floor from member fronts swept at `set_efforts` (checked: every member's
    e_ik n_i / loss_vib_none,i must give the same μ_k). `loss_vib_none` (B,) defaults to
    each front's own uncontrolled loss_vib."""
    if not fronts:
        raise ValueError("set_floor needs at least one front")
    none = np.asarray(
        [f.loss_vib_none for f in fronts] if loss_vib_none is None else loss_vib_none, np.float64
    )
    if none.shape != (len(fronts),):
        raise ValueError(f"loss_vib_none must have one value per front, got shape {none.shape}")
    mus = np.stack([f.efforts * f.n_values / l0 for f, l0 in zip(fronts, none, strict=True)])
    mu = mus.mean(axis=0)
    if not np.allclose(mus, mu, rtol=1e-9, atol=0):
        raise ValueError(
            "the fronts were not swept at one set multiplier (efforts e_ik must be "
            "μ_k loss_vib_none,i / n_i: use set_efforts)"
        )
    score = np.mean([f.loss_vib / l0 for f, l0 in zip(fronts, none, strict=True)], axis=0)
    lower = np.mean([f.lower / l0 for f, l0 in zip(fronts, none, strict=True)], axis=0)
    budget = np.sqrt(np.mean([f.v_rms**2 for f in fronts], axis=0))
    peak = np.max([f.v_peak for f in fronts], axis=0)
    return SetFloor(multipliers=mu, score=score, budget=budget, lower=lower, v_peak=peak)


def bound_set(
    members: Sequence[tuple[ModelConstants, Drive, PlantState | None]],
    multipliers: Sequence[float],
    weights: ObjectiveWeights = DEFAULT_WEIGHTS,
    cache_dir: str | os.PathLike | None = None,
    *,
    v_saturation: float | None = None,
    box: bool = True,
) -> tuple[SetFloor, list[Front]]:
    """The set floor of `members` ((constants, drive, initial_state) each) at the set
    multipliers μ_k (`set_efforts`), and the member fronts. Each member's uncontrolled
    loss_vib comes from a rollout of zero volts (`replay_loss_vib`), so that the efforts,
    and with them the cache keys, are known before any QP is built."""
    fronts = []
    for constants, drive, state in members:
        n_c = drive.dq.shape[0] // constants.substeps
        m = constants.actuator_matrix.shape[-2]
        zeros = jnp.zeros((n_c, N_LINKS, m), constants.omega.dtype)
        none = replay_loss_vib(constants, drive, zeros, state, weights)
        efforts = set_efforts(multipliers, [none], N_LINKS * m * n_c)[0]
        front = bound_front(constants, drive, state, efforts, weights, cache_dir,
                            v_saturation=v_saturation, box=box)  # fmt: skip
        fronts.append(dataclasses.replace(front, loss_vib_none=none))
    return set_floor(fronts), fronts

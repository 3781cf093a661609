"""Metrics of rollouts (MODEL.md §7). So far: divergence detection."""

from __future__ import annotations

import numpy as np

__all__ = ["DIVERGENCE_DEFLECTION_M", "find_divergence"]

# 5 mm at a patch centre: ~35× the largest uncontrolled patch deflection of the paper
# circle (0.14 mm), far outside the linear small-deflection model (MODEL.md §7).
DIVERGENCE_DEFLECTION_M = 5e-3


def find_divergence(t: np.ndarray, w_patch: np.ndarray, *states: np.ndarray) -> float | None:
    """Time of the first sample whose state is non-finite or whose patch deflection
    exceeds `DIVERGENCE_DEFLECTION_M`, or None. Arrays have the sample axis first."""
    w = np.asarray(w_patch)
    n = w.shape[0]
    bad = ~np.isfinite(w.reshape(n, -1)).all(axis=1) | (
        np.abs(np.nan_to_num(w, nan=np.inf)).reshape(n, -1).max(axis=1) > DIVERGENCE_DEFLECTION_M
    )
    for s in states:
        bad |= ~np.isfinite(np.asarray(s).reshape(n, -1)).all(axis=1)
    hits = np.flatnonzero(bad)
    return float(np.asarray(t)[hits[0]]) if hits.size else None

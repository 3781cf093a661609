"""Divergence (`flexjax.divergence`): the per-sample JAX rule of the environments and the
NumPy rule over a record of the metrics give the same verdict and the same reason on
hand-built samples whose answers are known (MODEL.md §7: non-finite, or |w| > 5 mm)."""

import jax.numpy as jnp
import numpy as np
import pytest

from flexjax.divergence import (
    DIVERGENCE_CODES,
    DIVERGENCE_DEFLECTION_M,
    DIVERGENCE_REASONS,
    divergence,
    find_divergence,
    sample_divergence,
)

W = np.full((3, 3), 1e-3)
Q = np.zeros((3, 5))

# (w (3, m) in m, q (3, r), q̇ (3, r)) → the expected code
CASES = {
    "fine": (W, Q, Q, 0),
    "at the limit is not above it": (np.full((3, 3), 5e-3), Q, Q, 0),
    "above by 1 µm": (np.where(np.eye(3) > 0, 5.001e-3, 1e-3), Q, Q, 2),
    "negative deflection counts by its size": (-np.full((3, 3), 6e-3), Q, Q, 2),
    "NaN velocity": (W, Q, np.where(np.eye(3, 5) > 0, np.nan, 0.0), 1),
    "inf coordinate beats a large deflection": (
        np.full((3, 3), 1.0), np.where(np.eye(3, 5) > 0, np.inf, 0.0), Q, 1,
    ),
}  # fmt: skip


def test_reasons_are_the_documented_texts():
    assert DIVERGENCE_DEFLECTION_M == 5e-3
    assert DIVERGENCE_REASONS == (
        "non-finite state", "patch deflection above 5 mm", "saturated limit cycle",
    )  # fmt: skip
    assert DIVERGENCE_CODES == {0: "", 1: DIVERGENCE_REASONS[0], 2: DIVERGENCE_REASONS[1]}


@pytest.mark.parametrize("name", list(CASES))
def test_sample_and_record_rules_agree(name):
    w, q, q_dot, code = CASES[name]
    w_max, got = sample_divergence(jnp.asarray(w), jnp.asarray(q), jnp.asarray(q_dot))
    assert int(got) == code
    if code != 1:
        assert float(w_max) == np.abs(w).max()
    # the same sample as sample 3 of a record of 5 fine samples
    t = np.arange(5) * 1e-3
    record = [np.stack([a] * 3 + [b] + [a]) for a, b in ((W, w), (Q, q), (Q, q_dot))]
    if code == 0:
        assert find_divergence(t, *record) is None
        assert divergence(t, *record) is None
    else:
        assert find_divergence(t, *record) == t[3]
        assert divergence(t, *record) == (t[3], DIVERGENCE_CODES[code])

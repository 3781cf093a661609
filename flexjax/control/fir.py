"""A finite-impulse-response feedforward of the planned rigid forcing (MODEL.md §6,
"Feedforward and preview").

Features. At control sample n the plan gives, per link l and controlled mode j = 1 … r_ff,
the rigid forcing per unit modal mass of the *nominal* plant (the model-based canceller's
input, `flexjax.control.feedforward`):

    f_lj(t_n) = (−ρ̈_l sin(α_l − β_l) g0_j − β̈_l g1_j) / m_j        (`flexjax.drive.rigid_force`)

The features of a run are f at every control sample, (N_c + 1, 3, r_ff) (`fir_features`).
They are linear in the two plant-free signals ρ̈ sin(α − β) and β̈ of each link, so for
r_ff ≥ 3 they span a rank-2 space per link and sample (the taps then have redundant
directions; harmless for a least-squares-like fit, and it keeps the canceller a lag-0 tap).

Window. A FIR of history H and preview P (both static) reads, at sample n, the features
of samples n − H … n + P (MODEL.md §6: a declared preview P reads n … n + P; P = 0 reads
the current sample only). Samples past the end of the run repeat the last (the platform
has stopped, as `flexjax.drive.preview`); samples before 0 repeat sample 0, the platform
at rest: every trajectory of the library starts from rest, where f(t_0) = 0, so this is
zero forcing before the start (`fir_window`).

Output. The voltages of link l at sample n, (3, m):

    V_n[l] = Σ_{k=0}^{H+P} taps[k, l] · f[n − H + k, l],   taps (H + P + 1, 3, m, r_ff)

(`fir_feedforward`), held over the period like every command. taps[H] is the lag-0 tap,
taps[H + p] reads p samples ahead, taps[H − h] h samples back. With taps[H] = −W_a diag(m)
and the others 0 it is the model-based canceller V_n = W_a (−m ⊙ f(t_n)) exactly
(`canceller_taps`).

Relative taps. `taps_from_relative` writes taps as the canceller's modal-force map times a
dimensionless Θ (H + P + 1, 3, r_ff, r_ff): the FIR commands the modal forces per unit
modal mass u_n = −Σ_k Θ[k] f[n − H + k] on modes 1 … r_ff through the synthesizer,
V_n = W_a (m ⊙ u_n); Θ[H] = I is the canceller. For r_ff = m this spans every voltage
map (W_a is invertible); for r_ff < m it keeps the voltages in W_a's column space (the
minimum-norm ones: the rest would only add spillover and effort). This is the tuning's
well-conditioned parametrisation (`train.tune_ff`).

Feedback and feedforward add: `fir_with_feedback(feedback)` (as
`flexjax.control.with_feedback` for the canceller).
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from flexjax._pytree import pytree_dataclass, static_field
from flexjax.constants import ModelConstants
from flexjax.control.feedforward import feedforward_plus
from flexjax.control.modal import synthesizer_matrix
from flexjax.drive import SampledMotion, rigid_force
from flexjax.loop import Controller, Measurement

__all__ = [
    "FIR",
    "canceller_matrix",
    "canceller_taps",
    "fir_features",
    "fir_feedforward",
    "fir_params",
    "fir_window",
    "fir_with_feedback",
    "taps_from_relative",
]


@pytree_dataclass
class FIR:
    """Parameters of `fir_feedforward`: the taps (shared by every run) and the run's plan.

    `taps[k]` multiplies the features of sample n − history + k.
    """

    taps: Array  # (H + P + 1, 3, m, r_ff) volts per unit of f (modal forcing per unit mass)
    features: Array  # (N_c + 1, 3, r_ff) f per unit modal mass at the control samples
    history: int = static_field(default=0)  # H ≥ 0 past samples read
    preview: int = static_field(default=0)  # P ≥ 0 future samples read

    @property
    def window(self) -> int:
        """H + P + 1, the number of samples read at each sample."""
        return self.history + self.preview + 1

    def init_state(self) -> Array:
        """The controller state to start a rollout with: sample index 0 (int32 ())."""
        return jnp.zeros((), jnp.int32)


def _check_window(history: int, preview: int) -> None:
    for name, value in (("history", history), ("preview", preview)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ValueError(f"{name} must be an integer ≥ 0 (samples), got {value!r}")


def _check_modes(constants: ModelConstants, r_ff: int) -> None:
    limit = min(constants.n_patches, constants.r_sim)
    if not 1 <= r_ff <= limit:
        raise ValueError(
            f"r_ff={r_ff!r} must lie in 1 … {limit}: m={constants.n_patches} patches set at "
            f"most m modal forces exactly, and r={constants.r_sim} modes are simulated"
        )


def fir_features(constants: ModelConstants, motion: SampledMotion, r_ff: int) -> Array:
    """The features of a run, (N_c + 1, 3, r_ff): f_j(t_n) per unit modal mass on modes
    1 … `r_ff` of the plant `constants` (the controller's model: pass the nominal plant) at
    the control samples of `motion` (`flexjax.drive.sample_motion` on the grid of
    `constants`), as the canceller computes them (`feedforward_forces`)."""
    _check_modes(constants, r_ff)
    s = motion.samples
    slider = s.rho_dd * jnp.sin(constants.guide_angle - s.beta)  # (N_c + 1, 3)
    return rigid_force(constants, slider, s.beta_dd)[..., :r_ff]


def canceller_matrix(constants: ModelConstants, r_ff: int) -> Array:
    """C = W_a diag(m) per link, (3, m, r_ff): the voltages of the modal forces m ⊙ u for
    u per unit modal mass (`flexjax.control.modal.synthesize`); the canceller is V = −C f."""
    _check_modes(constants, r_ff)
    return synthesizer_matrix(constants, r_ff) * constants.modal_mass[:, None, :r_ff]


def taps_from_relative(canceller: Array, relative: Array) -> Array:
    """taps[k, l] = −C[l] Θ[k, l], (K, 3, m, r_ff), from the canceller matrix C (3, m, r_ff)
    (`canceller_matrix`) and the relative taps Θ (K, 3, r_ff, r_ff): the FIR whose modal
    forces per unit modal mass on modes 1 … r_ff are u_n = −Σ_k Θ[k] f[n − H + k]."""
    return -jnp.einsum("lmi,klij->klmj", canceller, relative)


def canceller_taps(
    constants: ModelConstants, r_ff: int, history: int = 0, preview: int = 0, scale: float = 1.0
) -> Array:
    """The taps (H + P + 1, 3, m, r_ff) of `scale` × the model-based canceller of modes
    1 … `r_ff` of `constants`: taps[H] = −scale · W_a diag(m), the others 0. With
    scale = 1 `fir_feedforward` equals `flexjax.control.feedforward` sample for sample."""
    _check_window(history, preview)
    c = canceller_matrix(constants, r_ff)
    taps = jnp.zeros((history + preview + 1, *c.shape), c.dtype)
    return taps.at[history].set(-scale * c)


def fir_params(
    constants: ModelConstants,
    motion: SampledMotion,
    r_ff: int = 3,
    history: int = 0,
    preview: int = 0,
    taps: Array | None = None,
) -> FIR:
    """The FIR of a run: the features of `motion` on the plant `constants`
    (`fir_features`) and `taps` (H + P + 1, 3, m, r_ff); None: the canceller's
    (`canceller_taps` of `constants`)."""
    _check_window(history, preview)
    if taps is None:
        taps = canceller_taps(constants, r_ff, history, preview)
    expected = (history + preview + 1, 3, constants.n_patches, r_ff)
    if tuple(taps.shape) != expected:
        raise ValueError(
            f"taps have shape {tuple(taps.shape)}, expected {expected} (K, 3, m, r_ff)"
        )
    return FIR(
        taps=taps,
        features=fir_features(constants, motion, r_ff),
        history=history,
        preview=preview,
    )


def fir_window(params: FIR, index: Array) -> Array:
    """The features read at sample `index` (int ()), (H + P + 1, 3, r_ff): rows
    n − H … n + P of `params.features`, clipped to the plan (before 0: sample 0, the
    platform at rest; past the end: the last sample, the platform stopped)."""
    last = params.features.shape[0] - 1
    rows = jnp.clip(index - params.history + jnp.arange(params.window), 0, last)
    return params.features[rows]


def fir_feedforward(params: FIR, state: Array, measurement: Measurement) -> tuple[Array, Array]:
    """V_n[l] = Σ_k taps[k, l] · f[n − H + k, l], (3, m), whatever is measured (open loop).

    `state` is the sample index n (int32 (), `params.init_state()`), returned as n + 1.
    The voltages take the measurement's dtype."""
    window = fir_window(params, state)  # (K, 3, r_ff)
    volts = jnp.einsum("klmj,klj->lm", params.taps, window)
    return volts.astype(measurement.v_sensor.dtype), state + 1


def fir_with_feedback(feedback: Controller) -> Controller:
    """The controller `fir_feedforward` + `feedback` (MODEL.md §6: they add;
    `flexjax.control.feedforward.feedforward_plus`). params: (FIR, feedback's params);
    state: (sample index int32 (), feedback's state), initially (`FIR.init_state()`,
    feedback's initial state); voltages V = V_ff + V_fb (3, m), before the amplifier
    clips their sum."""
    return feedforward_plus(fir_feedforward, feedback)

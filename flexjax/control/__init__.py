"""Control laws, one per file: pure functions `(params, state, measurement) -> (voltages,
state)` (the `flexjax.loop.Controller` protocol).

Each law has a parameter pytree with a `build` (or builder function) and, where it keeps
state, an `init_state()`. The paper's presets, which run rollouts to design their gains,
live one layer up, in `flexjax.presets`.
"""

from flexjax.control.delay import DelayState, delayed, delayed_init
from flexjax.control.dvf import VelocityFeedback, velocity_feedback
from flexjax.control.emc import (
    OnlineEMC,
    emc_gains,
    emc_ratios,
    imsc_gains,
    modal_energies,
    online_emc,
)
from flexjax.control.estimation import RateEstimator, estimate_rate, lowpass_coefficient
from flexjax.control.feedforward import (
    Feedforward,
    feedforward,
    feedforward_params,
    feedforward_plus,
    with_feedback,
)
from flexjax.control.fir import FIR, fir_feedforward, fir_params, fir_with_feedback
from flexjax.control.horizon import horizon_lqg, horizon_lqg_params, replay, replay_params
from flexjax.control.lqg import LQG, LQGState, lqg, lqg_model, lqg_params
from flexjax.control.lqr import lqr_gains
from flexjax.control.modal import (
    ModalGains,
    controlled_modes,
    modal_coordinates,
    modal_estimate,
    modal_feedback,
    modal_filter_matrix,
    modal_law,
    synthesizer_matrix,
    velocity_cutoff_hz,
)
from flexjax.control.open_loop import constant_voltage, no_control
from flexjax.control.ppf import PPF, ppf

__all__ = [
    "DelayState",
    "FIR",
    "Feedforward",
    "LQG",
    "LQGState",
    "ModalGains",
    "OnlineEMC",
    "PPF",
    "RateEstimator",
    "VelocityFeedback",
    "constant_voltage",
    "controlled_modes",
    "delayed",
    "delayed_init",
    "emc_gains",
    "emc_ratios",
    "estimate_rate",
    "feedforward",
    "feedforward_params",
    "feedforward_plus",
    "fir_feedforward",
    "fir_params",
    "fir_with_feedback",
    "horizon_lqg",
    "horizon_lqg_params",
    "imsc_gains",
    "lowpass_coefficient",
    "lqg",
    "lqg_model",
    "lqg_params",
    "lqr_gains",
    "modal_coordinates",
    "modal_energies",
    "modal_estimate",
    "modal_feedback",
    "modal_filter_matrix",
    "modal_law",
    "no_control",
    "online_emc",
    "ppf",
    "replay",
    "replay_params",
    "synthesizer_matrix",
    "velocity_cutoff_hz",
    "velocity_feedback",
    "with_feedback",
]

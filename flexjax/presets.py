"""The paper's presets and the named controllers with MODEL.md §6's defaults.

Above `flexjax.control` (the laws) because the presets run rollouts: EMC's ratios come
from an uncontrolled run.

`make_controller(name, constants, drive, ...)` returns a `ControllerSetup`: the pure
controller function, its parameters and initial state, and a JSON-able description.
EMC's ratios come from an uncontrolled run of the same drive (offline, as the paper);
DVF and PPF default to the gains that give mode 1 of link 1 the closed-loop damping ratio
of EMC (continuous-time poles, `flexjax.control.poles`).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np

from flexjax.constants import ModelConstants
from flexjax.control.dvf import VelocityFeedback, velocity_feedback
from flexjax.control.emc import (
    OnlineEMC,
    emc_gains,
    emc_ratios,
    imsc_gains,
    modal_energies,
    online_emc,
)
from flexjax.control.modal import (
    DEFAULT_CUTOFF_HZ,
    ModalGains,
    modal_coordinates,
    modal_feedback,
    modal_filter_matrix,
)
from flexjax.control.open_loop import no_control
from flexjax.control.poles import (
    match_damping,
    modal_state_matrix,
    mode_damping,
    ppf_state_matrix,
    velocity_feedback_state_matrix,
)
from flexjax.control.ppf import PPF, PPF_DAMPING, ppf
from flexjax.drive import Drive
from flexjax.loop import Controller, Sample
from flexjax.rollout import rollout

__all__ = [
    "CONTROLLERS",
    "SIMULATION_WEIGHTING",
    "EXPERIMENT_GAINS",
    "PAPER_RATIOS",
    "ControllerSetup",
    "uncontrolled_energies",
    "paper_simulation_emc",
    "paper_experiment_emc",
    "default_dvf_gain",
    "default_ppf_gain",
    "make_controller",
]

CONTROLLERS = ("none", "imsc", "emc", "emc-online", "mimsc", "dvf", "ppf")
SIMULATION_WEIGHTING = 3.39e-3  # λ whose LQR g_v is the experiment's 24.3 (MODEL.md §6)
EXPERIMENT_GAINS = {"g_q": 118.7, "g_v": 24.3, "mode2_ratio": 0.259}  # paper §4, link 1
PAPER_RATIOS = ((1.0, 0.315, 0.041), (1.0, 0.384, 0.036), (1.0, 0.291, 0.044))  # eq. (22)


@dataclasses.dataclass(frozen=True)
class ControllerSetup:
    controller: Controller
    params: Any
    state: Any
    description: dict


def uncontrolled_energies(constants: ModelConstants, drive: Drive, r_ctrl: int) -> jax.Array:
    """E_ij of eq. (14) from an uncontrolled run of `drive`: time-means of ω² q̂² + q̂̇² with
    the modal filter's estimates q̂ = W_s V_s, q̂̇ = W_s V̇_s, (3, r_ctrl)."""
    recorded = _uncontrolled(constants, drive)
    w_s = modal_filter_matrix(constants, r_ctrl)
    q_hat = modal_coordinates(w_s, recorded.measurement.v_sensor)
    q_hat_dot = modal_coordinates(w_s, recorded.measurement.v_sensor_rate)
    return modal_energies(q_hat, q_hat_dot, constants.omega[:, :r_ctrl])


def _record_measurement(constants: ModelConstants, sample: Sample) -> Sample:
    return sample.replace(controller_state=None)


@jax.jit
def _uncontrolled(constants: ModelConstants, drive: Drive) -> Sample:
    """The samples (N_c, ...) of an uncontrolled, noise-free run of `drive`."""
    return rollout(constants, drive, no_control, record=_record_measurement).recorded


def paper_simulation_emc(
    constants: ModelConstants,
    drive: Drive,
    r_ctrl: int = 3,
    weighting: float = SIMULATION_WEIGHTING,
    velocity: Literal["ideal", "estimated"] = "ideal",
    cutoff_hz: float = DEFAULT_CUTOFF_HZ,
) -> tuple[ModalGains, jax.Array]:
    """EMC of the "paper-simulation" preset and its ratios (3, r_ctrl) from `drive`."""
    energies = uncontrolled_energies(constants, drive, r_ctrl)
    ratios = emc_ratios(energies, constants.omega[:, :r_ctrl])
    gains = emc_gains(
        constants, ratios, weighting=weighting, velocity=velocity, cutoff_hz=cutoff_hz
    )
    return gains, ratios


def paper_experiment_emc(
    constants: ModelConstants,
    velocity: Literal["ideal", "estimated"] = "ideal",
    cutoff_hz: float = DEFAULT_CUTOFF_HZ,
) -> ModalGains:
    """The "paper-experiment" preset: link 1 only, r_ctrl = 2, the reported gains applied
    literally as in (10), mode-2 ratio 0.259; links 2 and 3 get no control."""
    on = jnp.asarray([1.0, 0.0, 0.0])
    ratios = jnp.stack([jnp.ones(3), jnp.full(3, EXPERIMENT_GAINS["mode2_ratio"])], -1)
    return emc_gains(
        constants,
        ratios,
        mode1_gains=(EXPERIMENT_GAINS["g_q"] * on, EXPERIMENT_GAINS["g_v"] * on),
        velocity=velocity,
        cutoff_hz=cutoff_hz,
    )


def _matched_gain(constants: ModelConstants, reference: ModalGains, state_matrix) -> float:
    """The gain g at which mode 1 of link 1 under `state_matrix(g)` has the closed-loop
    damping ratio of `reference` (EMC)."""
    w1 = float(constants.omega[0, 0])
    target = mode_damping(modal_state_matrix(constants, reference, 0), w1)
    return match_damping(lambda g: mode_damping(state_matrix(g), w1), target)


def default_dvf_gain(constants: ModelConstants, reference: ModalGains) -> float:
    """DVF gain giving mode 1 of link 1 the closed-loop damping of `reference` (EMC)."""
    return _matched_gain(
        constants, reference, lambda g: velocity_feedback_state_matrix(constants, g, 0)
    )


def default_ppf_gain(constants: ModelConstants, reference: ModalGains, r_ctrl: int) -> float:
    """PPF gain giving mode 1 of link 1 the closed-loop damping of `reference` (EMC)."""
    return _matched_gain(
        constants, reference, lambda g: ppf_state_matrix(constants, g, r_ctrl, 0, PPF_DAMPING)
    )


def make_controller(
    name: str,
    constants: ModelConstants,
    drive: Drive,
    r_ctrl: int = 3,
    weighting: float = SIMULATION_WEIGHTING,
    velocity: Literal["ideal", "estimated"] = "ideal",
    cutoff_hz: float = DEFAULT_CUTOFF_HZ,
    preset: Literal["paper-simulation", "paper-experiment"] = "paper-simulation",
) -> ControllerSetup:
    """The controller `name` (one of `CONTROLLERS`) for the plant `constants` on `drive`."""
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; choose one of {CONTROLLERS}")
    if preset not in ("paper-simulation", "paper-experiment"):
        raise ValueError(f"unknown controller preset {preset!r}")
    description: dict = {"name": name, "preset": preset, "velocity": velocity}
    if name == "none":
        return ControllerSetup(no_control, None, None, description)
    if preset == "paper-experiment":
        r_ctrl = 2
        emc = paper_experiment_emc(constants, velocity, cutoff_hz)
        # Links 2 and 3 are not controlled in the experiment: no ratios for them.
        ratios = np.asarray([[1.0, EXPERIMENT_GAINS["mode2_ratio"]], [0.0, 0.0], [0.0, 0.0]])
    else:
        emc, ratios = paper_simulation_emc(constants, drive, r_ctrl, weighting, velocity, cutoff_hz)
    # The experiment's EMC gains are given, not derived from λ; IMSC and MIMSC still use λ.
    uses_weighting = preset == "paper-simulation" or name in ("imsc", "mimsc")
    description.update(
        r_ctrl=r_ctrl, weighting=weighting if uses_weighting else None, cutoff_hz=cutoff_hz
    )
    if name == "emc":
        description["emc_ratios"] = np.asarray(ratios).tolist()
        params = emc
    elif name == "emc-online":
        params = OnlineEMC.build(emc)
        description["window_s"] = params.window_s
        return ControllerSetup(
            online_emc, params, params.init_state(), _with_gains(description, emc)
        )
    elif name in ("imsc", "mimsc"):
        params = imsc_gains(constants, r_ctrl, weighting, velocity, cutoff_hz)
        if preset == "paper-experiment":
            params = params.replace(
                g_q=params.g_q * emc.g_q[:, :1].astype(bool),
                g_v=params.g_v * emc.g_v[:, :1].astype(bool),
            )
        if name == "mimsc":
            params = params.replace(selection="max_energy")
    elif name == "dvf":
        gain = default_dvf_gain(constants, emc)
        params = VelocityFeedback.build(constants, gain, velocity, cutoff_hz)
        if preset == "paper-experiment":
            params = params.replace(gain=params.gain * jnp.asarray([1.0, 0.0, 0.0])[:, None])
        description["gain"] = gain
        return ControllerSetup(velocity_feedback, params, params.init_state(), description)
    else:  # ppf
        gain = default_ppf_gain(constants, emc, r_ctrl)
        mask = jnp.asarray([1.0, 0.0, 0.0] if preset == "paper-experiment" else [1.0] * 3)[:, None]
        params = PPF.build(constants, gain * mask, r_ctrl)
        description["gain"] = gain
        return ControllerSetup(ppf, params, params.init_state(), description)
    return ControllerSetup(
        modal_feedback, params, params.init_state(), _with_gains(description, params)
    )


def _with_gains(description: dict, gains: ModalGains) -> dict:
    return dict(description, g_q=np.asarray(gains.g_q).tolist(), g_v=np.asarray(gains.g_v).tolist())

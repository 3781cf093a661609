"""The modal laws' designs at a suite's conditions, by their LQR weighting λ.

`lambda_family(suite, "paper_emc" | "imsc")` is λ → the `Classical` candidate of the law with
the suite's controlled modes and velocity filter. paper EMC's ratios (eq. 22) come from the
uncontrolled paper circle at the suite's conditions (`flexjax.presets.uncontrolled_energies`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import flexjax as fj
from flexjax.control import modal_feedback
from flexjax.control.emc import emc_gains, emc_ratios, imsc_gains
from flexjax.presets import uncontrolled_energies

from .runners import Classical

__all__ = ["lambda_candidate", "lambda_family"]


def lambda_family(
    suite: Any, family: str, velocity: str = "estimated", privileged: bool = False
) -> Callable[[float], Any]:
    """λ → the `train.harness.Classical` of `family` ("paper_emc" or "imsc") with the
    suite's modes, `velocity` ("estimated", or the privileged "ideal") and filter cutoff.
    paper EMC's ratios (eq. 22, from the uncontrolled paper circle at the suite's
    conditions; `flexjax.presets.paper_simulation_emc`) do not depend on λ: they are
    computed once, here."""

    c = suite.nominal
    r_ctrl = suite.config.controlled_modes(c)
    cutoff = suite.config.velocity_cutoff_hz()
    if family == "imsc":

        def gains(weighting: float) -> Any:
            return imsc_gains(c, r_ctrl, weighting, velocity, cutoff)
    elif family == "paper_emc":
        p = suite.params
        motion = fj.sample_motion(fj.PaperCircle(), p.geometry, p.dt, p.substeps)
        ratios = emc_ratios(uncontrolled_energies(c, fj.rigid_drive(motion, c), r_ctrl),
                            c.omega[:, :r_ctrl])  # fmt: skip

        def gains(weighting: float) -> Any:
            return emc_gains(c, ratios, weighting=weighting, velocity=velocity, cutoff_hz=cutoff)
    else:
        raise ValueError(f"no λ family {family!r}; choose 'paper_emc' or 'imsc'")

    def candidate(weighting: float) -> Any:
        g = gains(weighting)
        return Classical(modal_feedback, g, g.init_state(), privileged=privileged)

    return candidate


def lambda_candidate(suite: Any, family: str, weighting: float) -> Any:
    """`lambda_family(suite, family)` at λ = `weighting` ("estimated" velocity)."""
    return lambda_family(suite, family)(weighting)

"""Controllers: pure functions `(params, state, measurement) -> (voltages, state)`."""

from flexjax.control.base import Controller, Measurement
from flexjax.control.modal import (
    ModalGains,
    modal_feedback,
    modal_filter_matrix,
    synthesizer_matrix,
)
from flexjax.control.open_loop import constant_voltage, no_control

__all__ = [
    "Controller",
    "Measurement",
    "ModalGains",
    "modal_feedback",
    "modal_filter_matrix",
    "synthesizer_matrix",
    "constant_voltage",
    "no_control",
]

"""The tuning loop: optax Adam (or SGD) with a learning-rate schedule and gradient
clipping, early stopping on a validation loss, and non-finite losses or gradients
rejected (never applied) with a shrunken step retried instead. Needs optax
(`pip install 'flexjax[train]'`), imported only where it is used.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, Literal

import jax
import numpy as np
from jax import Array

__all__ = [
    "OptimizationResult",
    "OptimizerConfig",
    "StepRecord",
    "make_optimizer",
    "optimize",
    "tree_is_finite",
]


# --------------------------------------------------------------------------- optimisation


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    """The tuning loop's settings.

    `schedule`: "constant", "cosine" (decay to `final_fraction` of the rate over
    `steps`), "exponential" (× `decay_rate` per step) or "warmup_cosine" (linear warm-up
    over `warmup_steps`, then cosine). `clip_norm`: clip the gradient's global norm
    (None: off). Early stopping: every `eval_every` steps the validation loss is
    computed; training stops after `patience` evaluations without a relative improvement
    of `min_improvement`. A non-finite loss or gradient rejects the step: the parameters
    stay, the step is retried `backtrack` times smaller, at most `max_rejections` times in
    a row.
    """

    steps: int = 40
    optimizer: Literal["adam", "sgd"] = "adam"
    learning_rate: float = 0.05
    schedule: Literal["constant", "cosine", "exponential", "warmup_cosine"] = "cosine"
    final_fraction: float = 0.1
    decay_rate: float = 0.98
    warmup_steps: int = 0
    clip_norm: float | None = 1.0
    eval_every: int = 5
    patience: int = 3
    min_improvement: float = 1e-3
    backtrack: float = 0.5
    max_rejections: int = 6

    def __post_init__(self) -> None:
        if not (isinstance(self.steps, int) and self.steps >= 0):
            raise ValueError(f"steps must be an integer ≥ 0, got {self.steps!r}")
        if self.optimizer not in ("adam", "sgd"):
            raise ValueError(f"optimizer must be 'adam' or 'sgd', got {self.optimizer!r}")
        if self.schedule not in ("constant", "cosine", "exponential", "warmup_cosine"):
            raise ValueError(f"unknown schedule {self.schedule!r}")
        if not (self.learning_rate > 0 and math.isfinite(self.learning_rate)):
            raise ValueError(f"learning_rate must be finite and > 0, got {self.learning_rate!r}")
        if self.clip_norm is not None and not self.clip_norm > 0:
            raise ValueError(f"clip_norm must be > 0 or None, got {self.clip_norm!r}")
        if not (isinstance(self.eval_every, int) and self.eval_every >= 1):
            raise ValueError(f"eval_every must be an integer ≥ 1, got {self.eval_every!r}")
        if not (isinstance(self.patience, int) and self.patience >= 1):
            raise ValueError(f"patience must be an integer ≥ 1, got {self.patience!r}")
        if not 0 < self.backtrack < 1:
            raise ValueError(f"backtrack must lie in (0, 1), got {self.backtrack!r}")


def make_optimizer(config: OptimizerConfig):
    """The optax transformation of `config`: clipping, then Adam (or SGD) with the
    learning-rate schedule."""
    import optax

    lr, n = config.learning_rate, max(config.steps, 1)
    if config.schedule == "constant":
        schedule = optax.constant_schedule(lr)
    elif config.schedule == "cosine":
        schedule = optax.cosine_decay_schedule(lr, n, alpha=config.final_fraction)
    elif config.schedule == "exponential":
        schedule = optax.exponential_decay(lr, 1, config.decay_rate)
    else:
        schedule = optax.warmup_cosine_decay_schedule(
            0.0, lr, max(config.warmup_steps, 1), n, end_value=lr * config.final_fraction
        )
    base = optax.adam(schedule) if config.optimizer == "adam" else optax.sgd(schedule)
    if config.clip_norm is None:
        return base
    return optax.chain(optax.clip_by_global_norm(config.clip_norm), base)


def tree_is_finite(tree: Any) -> bool:
    """Whether every leaf of `tree` is finite (concrete arrays)."""
    return all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree.leaves(tree))


@dataclasses.dataclass
class StepRecord:
    """One iteration of `optimize`."""

    step: int
    loss: float  # training loss at the parameters after this step (if accepted)
    grad_norm: float
    accepted: bool
    step_scale: float  # multiplier of the optimizer's update (< 1 after rejections)
    validation: float | None = None
    reason: str | None = None  # why a step was rejected


@dataclasses.dataclass
class OptimizationResult:
    """The best parameters (lowest validation loss, else the last accepted) and the run."""

    params: Any
    best_step: int
    initial_loss: float
    final_loss: float  # training loss at `params`
    initial_validation: float | None
    best_validation: float | None
    history: list[StepRecord]
    stopped: str  # "steps", "early stopping" or "rejections"

    @property
    def rejected(self) -> list[StepRecord]:
        return [r for r in self.history if not r.accepted]

    def summary(self) -> dict[str, Any]:
        """The run in JSON-able numbers (for configuration records)."""
        return {
            "stopped": self.stopped,
            "steps_done": len(self.history),
            "best_step": self.best_step,
            "initial_train_loss": self.initial_loss,
            "final_train_loss": self.final_loss,
            "initial_validation_loss": self.initial_validation,
            "best_validation_loss": self.best_validation,
            "rejected_steps": [{"step": r.step, "reason": r.reason} for r in self.rejected],
        }


def _global_norm(tree: Any) -> float:
    return float(np.sqrt(sum(np.sum(np.square(np.asarray(x))) for x in jax.tree.leaves(tree))))


def optimize(
    value_and_grad: Callable[[Any], tuple[Array, Any]],
    params: Any,
    config: OptimizerConfig = OptimizerConfig(),
    validate: Callable[[Any], Array] | None = None,
    callback: Callable[[StepRecord], None] | None = None,
) -> OptimizationResult:
    """Minimise a loss from `params` with `value_and_grad(params) -> (loss, grads)`
    (jit it). `validate(params) -> loss` drives early stopping and the choice of the
    returned parameters. A step whose loss or gradient is non-finite is rejected: the
    parameters and optimizer state stay, and the step is retried with its update scaled
    by `config.backtrack`; it is reported in the history (and to `callback`) with its
    reason. Raises ValueError if the starting point itself is non-finite."""
    import optax

    optimizer = make_optimizer(config)
    loss, grads = value_and_grad(params)
    loss = float(loss)
    if not (math.isfinite(loss) and tree_is_finite(grads)):
        raise ValueError(f"the starting parameters give a non-finite loss ({loss}) or gradient")
    state = optimizer.init(params)
    initial_loss = loss
    validation = None if validate is None else float(validate(params))
    if validation is not None and not math.isfinite(validation):
        raise ValueError(
            f"the starting parameters give a non-finite validation loss ({validation})"
        )
    best = (validation if validation is not None else loss, params, 0, loss)
    history: list[StepRecord] = []
    scale, in_a_row, stale, stopped = 1.0, 0, 0, "steps"
    for step in range(1, config.steps + 1):
        updates, new_state = optimizer.update(grads, state, params)
        updates = jax.tree.map(lambda u, s=scale: s * u, updates)
        candidate = optax.apply_updates(params, updates)
        c_loss, c_grads = value_and_grad(candidate)
        c_loss = float(c_loss)
        finite_loss, finite_grad = math.isfinite(c_loss), tree_is_finite(c_grads)
        if not (finite_loss and finite_grad and tree_is_finite(candidate)):
            reason = "non-finite loss" if not finite_loss else "non-finite gradient"
            record = StepRecord(step, c_loss, math.nan, False, scale, reason=reason)
            history.append(record)
            if callback is not None:
                callback(record)
            scale *= config.backtrack
            in_a_row += 1
            if in_a_row >= config.max_rejections:
                stopped = "rejections"
                break
            continue
        params, state, loss, grads = candidate, new_state, c_loss, c_grads
        in_a_row = 0
        record = StepRecord(step, loss, _global_norm(grads), True, scale)
        if validate is None:
            if loss < best[0]:
                best = (loss, params, step, loss)
        elif step % config.eval_every == 0 or step == config.steps:
            value = float(validate(params))
            record.validation = value
            if math.isfinite(value) and value < best[0] * (1 - config.min_improvement):
                best, stale = (value, params, step, loss), 0
            else:
                stale += 1
        history.append(record)
        if callback is not None:
            callback(record)
        if validate is not None and stale >= config.patience:
            stopped = "early stopping"
            break
    return OptimizationResult(
        params=best[1],
        best_step=best[2],
        initial_loss=initial_loss,
        final_loss=best[3],
        initial_validation=validation,
        best_validation=best[0] if validate is not None else None,
        history=history,
        stopped=stopped,
    )

"""Gradient-based tuning of modal gains through whole closed-loop trajectories.

- `parametrisations`: what is tuned (`EMCTuning`, `IMSCTuning`, `WeightingTuning`);
- `batch`: robust batches, trajectories × plant draws (`build_batch`, `RobustBatch`);
- `loss`: the objective summed over each rollout (`controller_losses`, any controller;
  `rollout_losses`, modal feedback), averaged over the batch (`make_loss`);
- `optimize`: the optax loop with early stopping and rejected non-finite steps.

The trajectories come from `flexjax.trajectories.sample_trajectories` and the plants from
`flexjax.randomize.draw_many`: the project's one sampler and one plant spread.
"""

from flexjax.tuning.batch import InitialDisturbance, Member, RobustBatch, build_batch, shard_batch
from flexjax.tuning.loss import batch_loss, controller_losses, make_loss, rollout_losses
from flexjax.tuning.optimize import (
    OptimizationResult,
    OptimizerConfig,
    StepRecord,
    make_optimizer,
    optimize,
    tree_is_finite,
)
from flexjax.tuning.parametrisations import (
    PARAMETRISATIONS,
    EMCParams,
    EMCTuning,
    IMSCParams,
    IMSCTuning,
    Parametrisation,
    Positivity,
    WeightingParams,
    WeightingTuning,
    make_parametrisation,
)

__all__ = [
    "PARAMETRISATIONS",
    "EMCParams",
    "EMCTuning",
    "IMSCParams",
    "IMSCTuning",
    "InitialDisturbance",
    "Member",
    "OptimizationResult",
    "OptimizerConfig",
    "Parametrisation",
    "Positivity",
    "RobustBatch",
    "StepRecord",
    "WeightingParams",
    "WeightingTuning",
    "batch_loss",
    "build_batch",
    "controller_losses",
    "make_loss",
    "make_optimizer",
    "make_parametrisation",
    "optimize",
    "rollout_losses",
    "shard_batch",
    "tree_is_finite",
]

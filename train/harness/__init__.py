"""The one evaluator: suites of members, the runners of classical laws and policies, and
the metrics of their records (MODEL.md §7). Imports only `flexjax` and `envs`."""

from .designs import lambda_candidate, lambda_family
from .evaluate import Evaluation, evaluate, set_metrics
from .runners import (
    Candidate,
    Classical,
    Policy,
    VoltageLimit,
    noise_keys,
    run_classical,
    run_policy,
    zero_policy,
)
from .suite import (
    NOMINAL_SETS,
    SET_NAMES,
    HarnessConfig,
    MemberSet,
    Records,
    Suite,
    make_member_set,
    make_suite,
    member_trajectories,
)

__all__ = [
    "NOMINAL_SETS",
    "SET_NAMES",
    "Candidate",
    "Classical",
    "Evaluation",
    "HarnessConfig",
    "MemberSet",
    "Policy",
    "Records",
    "Suite",
    "VoltageLimit",
    "evaluate",
    "lambda_candidate",
    "lambda_family",
    "make_member_set",
    "make_suite",
    "member_trajectories",
    "noise_keys",
    "run_classical",
    "run_policy",
    "set_metrics",
    "zero_policy",
]

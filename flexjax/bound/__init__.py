"""The non-causal optimum per member and its floors: the bound of MODEL.md §7.

- `flexjax.bound.qp`: the QP of one member (per effort weight e: H, g, c from the
  member's period maps, the unconstrained and box-constrained optima, the certified
  lower bound), `MemberQP.front` at several efforts, `replay_loss_vib`;
- `flexjax.bound.sweep`: the sweep over efforts: a member's front through the cache
  (`bound_front`), the set's efforts, floor and fronts (`set_efforts`, `set_floor`,
  `bound_set`);
- `flexjax.bound.cache`: the disk cache of fronts (`member_key`, `VERSION`).

Every name below is importable from `flexjax.bound` (the path it had as one module).
"""

from flexjax.bound.cache import VERSION, member_key
from flexjax.bound.qp import (
    BoxSolution,
    Front,
    MemberQP,
    _check_against_rollout,  # noqa: F401  (read by tests/flexjax/test_bound.py)
    quadratic,
    replay_loss_vib,
    voltage_schedule,
)
from flexjax.bound.sweep import SetFloor, bound_front, bound_set, set_efforts, set_floor
from flexjax.member_problem import period_maps

__all__ = [
    "VERSION",
    "BoxSolution",
    "Front",
    "MemberQP",
    "SetFloor",
    "bound_front",
    "bound_set",
    "member_key",
    "period_maps",
    "quadratic",
    "replay_loss_vib",
    "set_efforts",
    "set_floor",
    "voltage_schedule",
]

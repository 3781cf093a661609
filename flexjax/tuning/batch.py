"""Robust batches: B closed-loop rollouts to average a loss over.

A batch is the product trajectories × plant draws (member (s, p) at index s·P + p), each
member's rigid forcing integrated with its own plant, and an initial disturbance per
member. The plants come from `flexjax.randomize.draw_many`: only the drawn leaves carry
the batch axis, so the rollout keeps A_s, A_a and the shapes shared (`RobustBatch.in_axes`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from flexjax._pytree import pytree_dataclass, static_field
from flexjax.constants import ModelConstants
from flexjax.drive import Drive, rigid_drive, sample_motion
from flexjax.params import Geometry
from flexjax.plant import PlantState
from flexjax.randomize import DRAWN_LEAVES, draw_axes

__all__ = ["InitialDisturbance", "Member", "RobustBatch", "build_batch", "shard_batch"]


@dataclasses.dataclass(frozen=True)
class InitialDisturbance:
    """Each member starts, with probability `fraction`, from q̇(0) ~ N(0, σ²) per mode,
    σ = `std` (q per unit √(m_b L): w ≈ 0.1 mm at q ≈ 1e−5, and q̇ ≈ ω q ≈ 6e−3 on the
    paper circle); the others start at rest."""

    fraction: float = 0.5
    std: float = 1e-3

    def __post_init__(self) -> None:
        if not 0 <= self.fraction <= 1:
            raise ValueError(f"disturbed fraction must lie in [0, 1], got {self.fraction!r}")
        if not self.std >= 0:
            raise ValueError(f"disturbance std must be ≥ 0, got {self.std!r}")


@dataclasses.dataclass(frozen=True)
class Member:
    """What one batch member is (host-side bookkeeping, not traced)."""

    trajectory: int  # index into the trajectory list
    plant: int  # index of the plant draw
    motion_end_s: float
    disturbed: bool


@pytree_dataclass
class RobustBatch:
    """B members: their plants, drives and initial states.

    `constants` carries a leading axis B on the `flexjax.randomize.DRAWN_LEAVES` only
    (the others are shared). With `shared_drive` the drive is one trajectory's forcing
    (N, ...), computed with the nominal plant and shared by all members (memory N instead
    of B·N; the increments of a ±5 % frequency draw then differ by 0.04–1.4 %).
    """

    constants: ModelConstants  # drawn leaves (B, ...), the rest shared
    drive: Drive  # (B, N, ...), or (N, ...) with shared_drive
    initial_state: PlantState  # (B, 3, r)
    shared_drive: bool = static_field(default=False)

    @property
    def size(self) -> int:
        return self.initial_state.q.shape[0]

    @property
    def n_samples(self) -> int:
        n = self.drive.dq.shape[0 if self.shared_drive else 1]
        return n // self.constants.substeps

    @property
    def in_axes(self) -> dict[str, Any]:
        """`rollout_batch`'s in_axes of this batch."""
        axes: dict[str, Any] = {"constants": draw_axes(self.constants), "initial_state": 0}
        if not self.shared_drive:
            axes["drive"] = 0
        return axes


def build_batch(
    geometry: Geometry,
    constants: ModelConstants,
    trajectories: Sequence[Any],
    plants: ModelConstants,
    seed: int,
    horizon_s: float,
    disturbance: InitialDisturbance = InitialDisturbance(),
) -> tuple[RobustBatch, list[Member]]:
    """The product batch `trajectories` × `plants` (`draw_many`, P draws), each member's
    forcing integrated with its own plant; initial disturbances drawn from `seed`."""
    n_plants = plants.omega.shape[0]
    motions = [
        sample_motion(t, geometry, constants.dt, constants.substeps, duration=horizon_s)
        for t in trajectories
    ]
    lengths = {m.since_stop.shape[0] for m in motions}
    if len(lengths) != 1:
        raise ValueError(f"trajectories disagree on the number of plant steps: {sorted(lengths)}")
    t_idx = np.repeat(np.arange(len(motions)), n_plants)
    p_idx = np.tile(np.arange(n_plants), len(motions))
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *motions)
    member_motions = jax.tree.map(lambda x: x[t_idx], stacked)
    member_plants = plants.replace(**{name: getattr(plants, name)[p_idx] for name in DRAWN_LEAVES})
    axes = draw_axes(member_plants)
    drive = jax.jit(jax.vmap(rigid_drive, in_axes=(0, axes)))(member_motions, member_plants)
    size = len(t_idx)
    rng = np.random.default_rng(seed)
    disturbed = rng.uniform(size=size) < disturbance.fraction
    q_dot = rng.normal(scale=disturbance.std, size=(size, *constants.omega.shape))
    q_dot = q_dot * disturbed[:, None, None]
    dtype = constants.omega.dtype
    state = PlantState(q=jnp.zeros(q_dot.shape, dtype), q_dot=jnp.asarray(q_dot, dtype))
    members = [
        Member(int(s), int(p), float(trajectories[s].motion_time), bool(d))
        for s, p, d in zip(t_idx, p_idx, disturbed, strict=True)
    ]
    return RobustBatch(constants=member_plants, drive=drive, initial_state=state), members


def shard_batch(
    batch: RobustBatch, mesh: jax.sharding.Mesh, mesh_axis: str = "batch"
) -> RobustBatch:
    """`batch` placed on `mesh` once: every member-indexed array split along axis 0 over
    `mesh_axis`, the shared ones replicated. Optional (a jitted sharded loss reshards
    unplaced inputs itself), but it saves that copy per call. B must be a multiple of the
    axis size."""
    from jax.sharding import NamedSharding, PartitionSpec

    devices = mesh.shape[mesh_axis]
    if batch.size % devices:
        raise ValueError(
            f"batch size {batch.size} is not a multiple of the {devices} devices of mesh "
            f"axis {mesh_axis!r}"
        )
    split = NamedSharding(mesh, PartitionSpec(mesh_axis))
    whole = NamedSharding(mesh, PartitionSpec())

    def place(axes, tree):
        return jax.tree.map(
            lambda a, x: jax.device_put(x, split if a == 0 else whole),
            axes, tree, is_leaf=lambda x: x is None,
        )  # fmt: skip

    return batch.replace(
        constants=place(draw_axes(batch.constants), batch.constants),
        drive=jax.device_put(batch.drive, whole if batch.shared_drive else split),
        initial_state=jax.device_put(batch.initial_state, split),
    )

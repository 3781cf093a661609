"""Platform trajectories t ↦ p(t) = (x_p, y_p, φ_p) (MODEL.md §2), and the one sampler
of training, validation and test sets.

Each family is a pytree (numeric fields are leaves, so a batch of trajectories of one
family is a pytree with a leading axis; the timing fields are static, since they fix the
number of steps). `pose(t)` is pure JAX and at least twice differentiable in t; the
piecewise definitions use `jnp.where` on half-open intervals [a, b), so the derivative at
a knot is that of the piece that starts there (with `jnp.clip` it would be the average).

`sample_trajectories(split, seed, n, horizon_s, mix)` draws every trajectory set of the
project (tuning, the environments' pools, the benchmark's test sets): the split's name is
part of the random stream, so equal seeds of different splits draw different sets, and
`check_disjoint` verifies on content (`trajectory_hash`) that no trajectory is in two
splits (MODEL.md §7). The paper circle itself is a test member only: the sampler never
draws it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from flexjax._pytree import pytree_dataclass, static_field
from flexjax.geometry import HOME_POSE

__all__ = [
    "smoothstep",
    "smoothstep_integral",
    "PaperCircle",
    "PointToPoint",
    "RandomSmooth",
    "SPLITS",
    "Trajectory",
    "TrajectoryMix",
    "check_disjoint",
    "describe_trajectory",
    "sample_trajectories",
    "trajectory_hash",
]

SPLITS = ("train", "validation", "test")


def smoothstep(s: Array) -> Array:
    """Quintic 10s³ − 15s⁴ + 6s⁵: 0 → 1 on [0, 1] with zero slope and curvature at both ends."""
    return s**3 * (10 - 15 * s + 6 * s**2)


def smoothstep_integral(s: Array) -> Array:
    """∫₀ˢ smoothstep = 2.5s⁴ − 3s⁵ + s⁶ (equals 1/2 at s = 1)."""
    return s**4 * (2.5 - 3 * s + s**2)


@pytree_dataclass
class PaperCircle:
    """Eq. (21) with a smooth start and stop: x = r cos(2πf τ) + x_c, y = r sin(2πf τ) + y_c.

    The time scaling τ(t) has τ̇ rising 0 → 1 over `t_ramp` (quintic smoothstep), staying 1,
    and falling back to 0 over `t_ramp`, so that exactly `n_rev` revolutions are made by
    t_stop = n_rev/f + t_ramp; the platform then rests for `rest` seconds.
    Defaults: r = 10 mm, centre (−10 mm, 0), f = 5 Hz, φ = π/6, 5 revolutions, 1 ms ramp.
    """

    radius: Array | float = 0.010
    center_x: Array | float = -0.010
    center_y: Array | float = 0.0
    phi: Array | float = math.pi / 6
    frequency_hz: float = static_field(default=5.0)
    n_rev: int = static_field(default=5)
    t_ramp: float = static_field(default=1e-3)
    rest: float = static_field(default=0.3)

    def __post_init__(self) -> None:
        for name in ("frequency_hz", "t_ramp"):
            if not (getattr(self, name) > 0):
                raise ValueError(f"{name} must be positive, got {getattr(self, name)!r}")
        if self.rest < 0:
            raise ValueError(f"rest must be ≥ 0 s, got {self.rest!r}")
        if not (isinstance(self.n_rev, int) and self.n_rev >= 1):
            raise ValueError(f"n_rev must be an integer ≥ 1, got {self.n_rev!r}")
        if self.t_ramp > self.n_rev / self.frequency_hz:
            raise ValueError(
                f"t_ramp={self.t_ramp!r} s exceeds the motion time n_rev/f="
                f"{self.n_rev / self.frequency_hz!r} s"
            )

    @property
    def motion_time(self) -> float:
        """t_stop: the end of the motion (s)."""
        return self.n_rev / self.frequency_hz + self.t_ramp

    @property
    def duration(self) -> float:
        return self.motion_time + self.rest

    def time_scaling(self, t: Array) -> Array:
        """τ(t) (s of the literal eq. (21) clock); 0 before t = 0 (the platform waits at
        its start pose)."""
        tr, t_stop = self.t_ramp, self.motion_time
        tau_total = self.n_rev / self.frequency_hz
        ramp_up = tr * smoothstep_integral(t / tr)
        cruise = tr / 2 + (t - tr)
        ramp_down = tau_total - tr * smoothstep_integral((t_stop - t) / tr)
        return jnp.where(
            t < 0,
            0.0,
            jnp.where(
                t < tr,
                ramp_up,
                jnp.where(t < t_stop - tr, cruise, jnp.where(t < t_stop, ramp_down, tau_total)),
            ),
        )

    def pose(self, t: Array) -> Array:
        angle = 2 * math.pi * self.frequency_hz * self.time_scaling(t)
        x = self.radius * jnp.cos(angle) + self.center_x
        y = self.radius * jnp.sin(angle) + self.center_y
        return jnp.stack([x, y, jnp.broadcast_to(jnp.asarray(self.phi, x.dtype), x.shape)], -1)


@pytree_dataclass
class PointToPoint:
    """Rest-to-rest quintic move from `start` to `end` (poses (3,)), after `delay` seconds
    at `start`, taking `move_time`, then `rest` seconds at `end`."""

    start: Array
    end: Array
    move_time: float = static_field(default=0.2)
    rest: float = static_field(default=0.3)
    delay: float = static_field(default=0.0)

    def __post_init__(self) -> None:
        if not (self.move_time > 0):
            raise ValueError(f"move_time must be positive, got {self.move_time!r}")
        if self.rest < 0 or self.delay < 0:
            raise ValueError(f"rest and delay must be ≥ 0 s, got {self.rest!r}, {self.delay!r}")

    @property
    def motion_time(self) -> float:
        return self.delay + self.move_time

    @property
    def duration(self) -> float:
        return self.motion_time + self.rest

    def pose(self, t: Array) -> Array:
        start, end = jnp.asarray(self.start), jnp.asarray(self.end)
        s = (t - self.delay) / self.move_time
        progress = jnp.where(s < 0, 0.0, jnp.where(s < 1, smoothstep(s), 1.0))
        return start + (end - start) * progress[..., None]


@pytree_dataclass
class RandomSmooth:
    """p(t) = home + w(t) Σ_k a_k sin(2π f_k t + φ_k) per coordinate, with a window w that
    rises 0 → 1 over `t_window` and falls back before `motion_time` (quintic smoothstep),
    so the platform starts and ends at rest at `home`.

    Draw one with `RandomSmooth.sample(key)`; amplitudes are bounded so that the sum never
    leaves the box |Δx|, |Δy| ≤ `max_offset`, |Δφ| ≤ `max_rotation` around home, which lies
    inside the reachable workspace for the default geometry.
    """

    amplitude: Array  # (3, K)
    frequency_hz: Array  # (3, K)
    phase: Array  # (3, K)
    home: Array  # (3,)
    motion_time: float = static_field(default=1.0)
    t_window: float = static_field(default=0.05)
    rest: float = static_field(default=0.3)

    @property
    def duration(self) -> float:
        return self.motion_time + self.rest

    @classmethod
    def sample(
        cls,
        key: Array,
        n_harmonics: int = 3,
        max_offset: float = 0.015,
        max_rotation: float = math.radians(3.0),
        frequency_range_hz: tuple[float, float] = (0.5, 4.0),
        motion_time: float = 1.0,
        t_window: float = 0.05,
        rest: float = 0.3,
        home: tuple[float, float, float] = HOME_POSE,
        dtype=None,
    ) -> RandomSmooth:
        """A trajectory picked by `key` (jit-compatible; deterministic per key)."""
        k_amp, k_freq, k_phase = jax.random.split(key, 3)
        shape = (3, n_harmonics)
        weights = jax.random.dirichlet(k_amp, jnp.ones(n_harmonics), shape=(3,))
        limit = jnp.asarray([max_offset, max_offset, max_rotation])[:, None]
        amplitude = (weights * limit).astype(dtype or jnp.result_type(float))
        lo, hi = frequency_range_hz
        frequency = jax.random.uniform(k_freq, shape, minval=lo, maxval=hi, dtype=amplitude.dtype)
        phase = jax.random.uniform(k_phase, shape, maxval=2 * math.pi, dtype=amplitude.dtype)
        return cls(
            amplitude=amplitude,
            frequency_hz=frequency,
            phase=phase,
            home=jnp.asarray(home, dtype=amplitude.dtype),
            motion_time=motion_time,
            t_window=t_window,
            rest=rest,
        )

    def window(self, t: Array) -> Array:
        tw, tm = self.t_window, self.motion_time
        return jnp.where(
            t < 0,
            0.0,
            jnp.where(
                t < tw,
                smoothstep(t / tw),
                jnp.where(t < tm - tw, 1.0, jnp.where(t < tm, smoothstep((tm - t) / tw), 0.0)),
            ),
        )

    def pose(self, t: Array) -> Array:
        t = jnp.asarray(t)
        angle = 2 * math.pi * self.frequency_hz * t[..., None, None] + self.phase
        offset = jnp.sum(self.amplitude * jnp.sin(angle), axis=-1)  # (..., 3)
        return self.home + self.window(t)[..., None] * offset


Trajectory = PaperCircle | PointToPoint | RandomSmooth


# ---------------------------------------------------------------------------------------
# the sampler


@dataclasses.dataclass(frozen=True)
class TrajectoryMix:
    """How a set of trajectories of one `horizon_s` is drawn (seconds, metres, radians).

    Fractions of the set per family (normalised; rounded so that they sum to n):

    - circles: eq. (21) variants, radius and centre offset uniform, revolution frequency
      from `circle_frequencies_hz` with as many revolutions as fill `horizon_s − rest_s`,
      start ramp from `circle_ramps_s`;
    - random smooth: `RandomSmooth.sample` with `smooth_harmonics`, `smooth_offset_m`,
      `smooth_rotation_rad`, `smooth_frequency_hz`, `smooth_window_s`, moving for
      `horizon_s − rest_s`;
    - point to point: quintic moves between two poses uniform in a box around home, move
      time uniform in `p2p_move_s`, after a uniform delay (both rounded to
      `p2p_time_grid_s`, which bounds the number of distinct timings).
    """

    circles: float = 0.4
    random_smooth: float = 0.35
    point_to_point: float = 0.25
    rest_s: float = 0.3
    circle_radius_m: tuple[float, float] = (0.005, 0.012)
    circle_offset_m: float = 0.004
    circle_frequencies_hz: tuple[float, ...] = (4.0, 5.0, 6.0)
    circle_ramps_s: tuple[float, ...] = (1e-3, 2e-3, 5e-3, 10e-3)
    smooth_harmonics: int = 3
    smooth_offset_m: float = 0.015
    smooth_rotation_rad: float = math.radians(3.0)
    smooth_frequency_hz: tuple[float, float] = (0.5, 4.0)
    smooth_window_s: float = 0.05
    p2p_offset_m: float = 0.012
    p2p_rotation_rad: float = math.radians(2.0)
    p2p_move_s: tuple[float, float] = (0.1, 0.4)
    p2p_time_grid_s: float = 0.05

    def __post_init__(self) -> None:
        fractions = (self.circles, self.random_smooth, self.point_to_point)
        if not (all(f >= 0 and math.isfinite(f) for f in fractions) and sum(fractions) > 0):
            raise ValueError(f"family fractions must be ≥ 0 with a positive sum, got {fractions}")
        if not (math.isfinite(self.rest_s) and self.rest_s >= 0):
            raise ValueError(f"rest_s must be ≥ 0 s, got {self.rest_s!r}")

    @classmethod
    def only(cls, family: str, **options: Any) -> TrajectoryMix:
        """A mix of one family ("circles", "random_smooth" or "point_to_point")."""
        families = ("circles", "random_smooth", "point_to_point")
        if family not in families:
            raise ValueError(f"unknown family {family!r}; choose one of {families}")
        fractions = {name: float(name == family) for name in families}
        return cls(**{**fractions, **options})


def _split_index(split: str) -> int:
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose one of {SPLITS}")
    return SPLITS.index(split)


def _counts(mix: TrajectoryMix, n: int) -> np.ndarray:
    weights = np.array([mix.circles, mix.random_smooth, mix.point_to_point], dtype=float)
    share = weights / weights.sum() * n
    counts = np.floor(share).astype(int)
    for i in np.argsort(-(share - counts))[: n - counts.sum()]:
        counts[i] += 1
    return counts


def sample_trajectories(
    split: str,
    seed: int,
    n: int,
    horizon_s: float,
    mix: TrajectoryMix = TrajectoryMix(),
    dtype=None,
) -> list[Trajectory]:
    """`n` trajectories of duration `horizon_s` for `split` ("train", "validation" or
    "test"), deterministic in (split, seed): NumPy's generator seeded with (seed, split)
    draws the static timing fields, JAX's key fold_in(key(seed), split) the random smooth
    ones. Circles come first, then random smooth, then point-to-point moves."""
    motion = horizon_s - mix.rest_s
    if not motion > 0:
        raise ValueError(f"horizon_s={horizon_s!r} leaves no motion before the {mix.rest_s} s rest")
    if not (isinstance(n, (int, np.integer)) and n >= 0):
        raise ValueError(f"n must be an integer ≥ 0, got {n!r}")
    index = _split_index(split)
    rng = np.random.default_rng([int(seed), index])
    key = jax.random.fold_in(jax.random.key(int(seed)), index)
    dtype = dtype or jnp.result_type(float)
    n_circles, n_smooth, n_p2p = _counts(mix, int(n))
    out: list[Trajectory] = []
    for _ in range(n_circles):
        f = float(rng.choice(mix.circle_frequencies_hz))
        ramp = float(rng.choice(mix.circle_ramps_s))
        n_rev = max(1, int(math.floor((motion - ramp) * f + 1e-9)))
        stop = n_rev / f + ramp
        angle = rng.uniform(0, 2 * math.pi)
        offset = rng.uniform(0, mix.circle_offset_m)
        out.append(
            PaperCircle(
                radius=float(rng.uniform(*mix.circle_radius_m)),
                center_x=-0.010 + offset * math.cos(angle),
                center_y=offset * math.sin(angle),
                frequency_hz=f,
                n_rev=n_rev,
                t_ramp=ramp,
                rest=horizon_s - stop,
            )
        )
    for k in range(n_smooth):
        out.append(
            RandomSmooth.sample(
                jax.random.fold_in(key, k),
                n_harmonics=mix.smooth_harmonics,
                max_offset=mix.smooth_offset_m,
                max_rotation=mix.smooth_rotation_rad,
                frequency_range_hz=mix.smooth_frequency_hz,
                motion_time=motion,
                t_window=mix.smooth_window_s,
                rest=horizon_s - motion,
                dtype=dtype,
            )
        )
    home = np.asarray(HOME_POSE)
    box = np.array([mix.p2p_offset_m, mix.p2p_offset_m, mix.p2p_rotation_rad])
    grid = mix.p2p_time_grid_s
    for _ in range(n_p2p):
        move = min(max(grid * round(rng.uniform(*mix.p2p_move_s) / grid), grid), motion)
        delay = grid * math.floor(rng.uniform(0, motion - move) / grid + 1e-9)
        start = home + rng.uniform(-1, 1, 3) * box
        end = home + rng.uniform(-1, 1, 3) * box
        out.append(
            PointToPoint(
                start=jnp.asarray(start, dtype),
                end=jnp.asarray(end, dtype),
                move_time=move,
                delay=delay,
                rest=horizon_s - delay - move,
            )
        )
    return out


HASH_POINTS = 257  # poses sampled over a trajectory's duration for its content hash


def trajectory_hash(trajectory: Trajectory) -> str:
    """A content hash of `trajectory`: its family, duration, motion time and its poses at
    `HASH_POINTS` instants over the run (rounded to 1e−12), so that two trajectories that
    move alike hash alike however they were drawn."""
    times = jnp.linspace(0.0, float(trajectory.duration), HASH_POINTS)
    poses = np.asarray(jax.vmap(trajectory.pose)(times), dtype=np.float64)
    digest = hashlib.sha256(type(trajectory).__name__.encode())
    digest.update(np.asarray([trajectory.duration, trajectory.motion_time], np.float64).tobytes())
    digest.update(np.round(poses, 12).tobytes())
    return digest.hexdigest()[:16]


def check_disjoint(sets: Mapping[str, Sequence[Trajectory]]) -> dict[str, list[str]]:
    """The content hashes of each named set; raises ValueError naming the sets and the
    member when a trajectory is in two of them."""
    hashes = {name: [trajectory_hash(t) for t in members] for name, members in sets.items()}
    seen: dict[str, tuple[str, int]] = {}
    for name, values in hashes.items():
        for i, h in enumerate(values):
            if h in seen and seen[h][0] != name:
                other, j = seen[h]
                raise ValueError(
                    f"trajectory {i} of set {name!r} is trajectory {j} of set {other!r} "
                    f"(content hash {h}): the sets must be disjoint"
                )
            seen.setdefault(h, (name, i))
    return hashes


def describe_trajectory(trajectory: Trajectory) -> dict[str, Any]:
    """A JSON-able description: family and fields."""
    out: dict[str, Any] = {"family": type(trajectory).__name__}
    for f in dataclasses.fields(trajectory):
        value = getattr(trajectory, f.name)
        out[f.name] = value if isinstance(value, (int, float)) else np.asarray(value).tolist()
    return out

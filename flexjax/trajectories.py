"""Platform trajectories t ↦ p(t) = (x_p, y_p, φ_p) (MODEL.md §2).

Each family is a pytree (numeric fields are leaves, so a batch of trajectories of one
family is a pytree with a leading axis; the timing fields are static, since they fix the
number of steps). `pose(t)` is pure JAX and at least twice differentiable in t; the
piecewise definitions use `jnp.where` on half-open intervals [a, b), so the derivative at
a knot is that of the piece that starts there (with `jnp.clip` it would be the average).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax import Array

from flexjax._pytree import pytree_dataclass, static_field
from flexjax.geometry import HOME_POSE

__all__ = [
    "smoothstep",
    "smoothstep_integral",
    "PaperCircle",
    "PointToPoint",
    "RandomSmooth",
    "Trajectory",
]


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

"""Independent reference implementations used by the tests (NumPy/SciPy only).

Everything here is written from MODEL.md, not from the library: closed-form mode shapes
and modal integrals (§3), the 3-PRR layout and inverse kinematics (§1), and the paper
circle with its time scaling and its exact joint derivatives (§2), by implicit
differentiation of the loop-closure constraint |C_i − B_i| = L. The only library object
used is the jitted `rollout`, shared so that each drive shape compiles once.
"""

from __future__ import annotations

import math

import jax
import numpy as np
from scipy.optimize import brentq

from flexjax.rollout import rollout

rollout_jit = jax.jit(rollout, static_argnames=("controller", "record", "unroll", "weights"))

# Values printed in MODEL.md.
MODEL_EXACT_ROOTS = (3.926602, 7.068583, 10.210176, 13.351769, 16.493361)
MODEL_G0 = (-0.08685, 0.04686, -0.03249)
MODEL_HOME_RHO = 0.12912


def relative_rms(value: np.ndarray, reference: np.ndarray) -> float:
    """sqrt(Σ (value − reference)²) / sqrt(Σ reference²), pooled over every entry."""
    value, reference = np.asarray(value), np.asarray(reference)
    return float(np.sqrt(np.sum((value - reference) ** 2) / np.sum(reference**2)))


# --------------------------------------------------------------------------------------
# Assumed modes (MODEL.md §3)
# --------------------------------------------------------------------------------------


def pinned_free_roots(n: int) -> np.ndarray:
    """First n positive roots of tan θ = tanh θ by bracketing (SciPy brentq).

    On [jπ, jπ + π/2], g(θ) = sin θ − tanh θ cos θ changes sign exactly once.
    """
    roots = []
    for j in range(1, n + 1):
        g = lambda th: math.sin(th) - math.tanh(th) * math.cos(th)  # noqa: E731
        roots.append(brentq(g, j * math.pi, j * math.pi + math.pi / 2, xtol=1e-15, rtol=1e-15))
    return np.array(roots)


def mode_shape(theta, x, mass: float, length: float, derivative: int = 0) -> np.ndarray:
    """Y_j(x) of eq. (2), written out per derivative; theta (r,), x (n,) → (n, r)."""
    theta = np.asarray(theta, dtype=float)[None, :]
    x = np.atleast_1d(np.asarray(x, dtype=float))[:, None]
    k = theta / length
    u = k * x
    ratio = np.sin(theta) / np.sinh(theta)
    norm = 1.0 / (np.sqrt(mass * length) * np.sin(theta))
    if derivative == 0:
        body = np.sin(u) + ratio * np.sinh(u)
    elif derivative == 1:
        body = k * (np.cos(u) + ratio * np.cosh(u))
    elif derivative == 2:
        body = k**2 * (-np.sin(u) + ratio * np.sinh(u))
    elif derivative == 3:
        body = k**3 * (-np.cos(u) + ratio * np.cosh(u))
    else:
        raise ValueError(derivative)
    return norm * body


def modal_integrals_closed_form(theta, mass: float, length: float) -> dict[str, np.ndarray]:
    """m_j = ∫ρ_A Y², g0 = ∫ρ_A Y, g1 = ∫ρ_A x Y, curvature = ∫Y''², in closed form.

    With u = θx/L and r = sin θ / sinh θ the integrands are elementary:
    ∫₀^θ (sin u ± r sinh u)² du = θ/2 − sin2θ/4 + r²(sinh2θ/4 − θ/2) ± r(sin θ cosh θ − cos θ sinh θ),
    ∫₀^θ (sin u + r sinh u) du = 1 − cos θ + r(cosh θ − 1),
    ∫₀^θ u (sin u + r sinh u) du = sin θ − θ cos θ + r(θ cosh θ − sinh θ).
    Valid for any θ (exact or paper roots).
    """
    th = np.asarray(theta, dtype=float)
    r = np.sin(th) / np.sinh(th)
    rho_a = mass / length
    norm2 = 1.0 / (mass * length * np.sin(th) ** 2)
    base = th / 2 - np.sin(2 * th) / 4 + r**2 * (np.sinh(2 * th) / 4 - th / 2)
    cross = r * (np.sin(th) * np.cosh(th) - np.cos(th) * np.sinh(th))
    scale = length / th  # dx = (L/θ) du
    norm = 1.0 / (np.sqrt(mass * length) * np.sin(th))
    return {
        "modal_mass": rho_a * norm2 * scale * (base + cross),
        "g0": rho_a * norm * scale * (1 - np.cos(th) + r * (np.cosh(th) - 1)),
        "g1": rho_a
        * norm
        * scale**2
        * (np.sin(th) - th * np.cos(th) + r * (th * np.cosh(th) - np.sinh(th))),
        "curvature": norm2 * (th / length) ** 4 * scale * (base - cross),
    }


def patch_matrix_reference(theta, centers, patch_length, mass, length) -> np.ndarray:
    """A[k, j] = Y_j'(x_k + l/2) − Y_j'(x_k − l/2) from the analytic slope, (m, r)."""
    centers = np.asarray(centers, dtype=float)
    right = mode_shape(theta, centers + patch_length / 2, mass, length, derivative=1)
    left = mode_shape(theta, centers - patch_length / 2, mass, length, derivative=1)
    return right - left


def measured_omega(theta, f1: float = 92.5, f2: float = 241.3) -> np.ndarray:
    """ω_j of the "measured" model: 2πf_1, 2πf_2, then ω_2 (θ_j/θ_2)² (MODEL.md §3)."""
    theta = np.asarray(theta, dtype=float)
    omega = 2 * np.pi * f2 * (theta / theta[1]) ** 2
    omega[0] = 2 * np.pi * f1
    omega[1] = 2 * np.pi * f2
    return omega


# --------------------------------------------------------------------------------------
# Geometry and inverse kinematics (MODEL.md §1)
# --------------------------------------------------------------------------------------


def layout(base_side=0.6, platform_side=0.12):
    """A_i (3, 2), u_i (3, 2), α_i (3,), platform-frame joints c_i (3, 2) from MODEL.md §1."""
    s = base_side
    origins = np.array(
        [
            [s / 2, -s / (2 * math.sqrt(3))],
            [0.0, s / math.sqrt(3)],
            [-s / 2, -s / (2 * math.sqrt(3))],
        ]
    )
    alpha = np.radians([120.0, 240.0, 0.0])
    directions = np.stack([np.cos(alpha), np.sin(alpha)], axis=-1)
    angles = np.radians([0.0, 120.0, 240.0])
    local = platform_side / math.sqrt(3) * np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    return origins, directions, alpha, local


def ik_reference(pose, link_length=0.2):
    """ρ (3,), β (3,), the other root (3,) and the discriminant (3,), NumPy."""
    origins, directions, _, local = layout()
    x, y, phi = pose
    rotation = np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])
    joints = np.array([x, y]) + local @ rotation.T
    rel = joints - origins
    b = np.sum(rel * directions, axis=-1)
    c = np.sum(rel * rel, axis=-1) - link_length**2
    disc = b * b - c
    root = np.sqrt(np.maximum(disc, 0.0))
    rho = b - root
    link = rel - rho[:, None] * directions
    beta = np.arctan2(link[:, 1], link[:, 0])
    return rho, beta, b + root, disc


# --------------------------------------------------------------------------------------
# Paper circle (MODEL.md §2), in closed form
# --------------------------------------------------------------------------------------


def _smooth(s):
    return s**3 * (10 - 15 * s + 6 * s**2)


def _smooth_slope(s):
    return 30 * s**2 * (1 - s) ** 2


def _smooth_integral(s):
    return s**4 * (2.5 - 3 * s + s**2)


def circle_time_scaling(t, t_ramp: float, frequency_hz: float, n_rev: int):
    """τ, τ̇, τ̈ of the paper circle from MODEL.md §2 (vectorised over t).

    τ̇ = smoothstep(t/t_r) on [0, t_r), 1 on the cruise, smoothstep((t_stop − t)/t_r) on
    the last t_r, 0 after; τ is its integral, τ(t_stop) = n_rev / f.
    """
    t = np.asarray(t, dtype=float)
    tr = t_ramp
    total = n_rev / frequency_hz
    t_stop = total + tr
    s_up = np.clip(t / tr, 0.0, 1.0)
    s_down = np.clip((t_stop - t) / tr, 0.0, 1.0)
    up, cruise = t < tr, (t >= tr) & (t < t_stop - tr)
    down, after = (t >= t_stop - tr) & (t < t_stop), t >= t_stop
    tau = np.select(
        [up, cruise, down, after],
        [
            tr * _smooth_integral(s_up),
            tr / 2 + t - tr,
            total - tr * _smooth_integral(s_down),
            total,
        ],
    )
    tau_d = np.select([up, cruise, down, after], [_smooth(s_up), 1.0, _smooth(s_down), 0.0])
    tau_dd = np.select(
        [up, cruise, down, after],
        [_smooth_slope(s_up) / tr, 0.0, -_smooth_slope(s_down) / tr, 0.0],
    )
    return tau, tau_d, tau_dd


def circle_joint_motion(
    t,
    radius=0.010,
    center=(-0.010, 0.0),
    phi=math.pi / 6,
    frequency_hz=5.0,
    n_rev=5,
    t_ramp=1e-3,
    link_length=0.2,
):
    """ρ, ρ̇, ρ̈, β, β̇, β̈ of the paper circle, each (n, 3), in closed form.

    With d_i = C_i − B_i and B_i = A_i + ρ_i u_i, the constraint d·d = L² gives
    ρ̇ = d·Ċ / d·u, ρ̈ = (ḋ·ḋ + d·C̈) / d·u, ḋ = Ċ − ρ̇u, d̈ = C̈ − ρ̈u, and
    β̇ = (d × ḋ)/L², β̈ = (d × d̈)/L². φ is constant, so Ċ = Ṗ and C̈ = P̈.
    """
    t = np.atleast_1d(np.asarray(t, dtype=float))
    origins, directions, _, local = layout()
    tau, tau_d, tau_dd = circle_time_scaling(t, t_ramp, frequency_hz, n_rev)
    w = 2 * np.pi * frequency_hz
    angle = w * tau
    cos, sin = np.cos(angle), np.sin(angle)
    p = np.stack([radius * cos + center[0], radius * sin + center[1]], -1)[:, None, :]
    p_d = np.stack([-radius * sin * w * tau_d, radius * cos * w * tau_d], -1)[:, None, :]
    p_dd = np.stack(
        [
            -radius * cos * (w * tau_d) ** 2 - radius * sin * w * tau_dd,
            -radius * sin * (w * tau_d) ** 2 + radius * cos * w * tau_dd,
        ],
        -1,
    )[:, None, :]
    rotation = np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])
    rel = p + (local @ rotation.T - origins)[None]  # (n, 3, 2)
    b = np.sum(rel * directions, -1)
    c = np.sum(rel * rel, -1) - link_length**2
    rho = b - np.sqrt(b * b - c)
    d = rel - rho[..., None] * directions
    d_u = np.sum(d * directions, -1)
    rho_d = np.sum(d * p_d, -1) / d_u
    d_d = p_d - rho_d[..., None] * directions
    rho_dd = (np.sum(d_d * d_d, -1) + np.sum(d * p_dd, -1)) / d_u
    d_dd = p_dd - rho_dd[..., None] * directions
    cross = lambda a, b: a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]  # noqa: E731
    beta = np.arctan2(d[..., 1], d[..., 0])
    beta_d = cross(d, d_d) / link_length**2
    beta_dd = cross(d, d_dd) / link_length**2
    return rho, rho_d, rho_dd, beta, beta_d, beta_dd


def circle_force_terms(
    t: float,
    radius=0.010,
    center=(-0.010, 0.0),
    phi=math.pi / 6,
    frequency_hz=5.0,
    n_rev=5,
    t_ramp=1e-3,
    link_length=0.2,
):
    """(ρ̈_i sin(α_i − β_i), β̇_i, β̈_i) at one time t, as three lists of 3 floats.

    The same closed form as `circle_joint_motion`, in scalar Python arithmetic: a solver
    right-hand side calls it ~10⁵ times, where NumPy's per-call overhead would dominate.
    """
    tr = t_ramp
    total = n_rev / frequency_hz
    t_stop = total + tr
    if t < tr:
        s = t / tr
        tau, tau_d, tau_dd = tr * _smooth_integral(s), _smooth(s), _smooth_slope(s) / tr
    elif t < t_stop - tr:
        tau, tau_d, tau_dd = tr / 2 + t - tr, 1.0, 0.0
    elif t < t_stop:
        s = (t_stop - t) / tr
        tau, tau_d, tau_dd = total - tr * _smooth_integral(s), _smooth(s), -_smooth_slope(s) / tr
    else:
        tau, tau_d, tau_dd = total, 0.0, 0.0
    w = 2 * math.pi * frequency_hz
    angle = w * tau
    cos, sin = math.cos(angle), math.sin(angle)
    speed = w * tau_d
    px, py = radius * cos + center[0], radius * sin + center[1]
    vx, vy = -radius * sin * speed, radius * cos * speed
    ax = -radius * cos * speed**2 - radius * sin * w * tau_dd
    ay = -radius * sin * speed**2 + radius * cos * w * tau_dd
    origins, directions, alpha, local = _LAYOUT
    cphi, sphi = math.cos(phi), math.sin(phi)
    slider_terms, beta_d_list, beta_dd_list = [], [], []
    l2 = link_length**2
    for i in range(3):
        ux, uy = directions[i]
        rx = px + cphi * local[i][0] - sphi * local[i][1] - origins[i][0]
        ry = py + sphi * local[i][0] + cphi * local[i][1] - origins[i][1]
        b = rx * ux + ry * uy
        c = rx * rx + ry * ry - l2
        rho = b - math.sqrt(b * b - c)
        dx, dy = rx - rho * ux, ry - rho * uy
        d_u = dx * ux + dy * uy
        rho_d = (dx * vx + dy * vy) / d_u
        ddx, ddy = vx - rho_d * ux, vy - rho_d * uy
        rho_dd = (ddx * ddx + ddy * ddy + dx * ax + dy * ay) / d_u
        dddx, dddy = ax - rho_dd * ux, ay - rho_dd * uy
        beta = math.atan2(dy, dx)
        slider_terms.append(rho_dd * math.sin(alpha[i] - beta))
        beta_d_list.append((dx * ddy - dy * ddx) / l2)
        beta_dd_list.append((dx * dddy - dy * dddx) / l2)
    return slider_terms, beta_d_list, beta_dd_list


_LAYOUT = tuple(np.asarray(a).tolist() for a in layout())

"""Pinned-free assumed modes of a link and their modal integrals (MODEL.md §3).

Everything here is evaluated once, in NumPy float64, when model constants are built:
nothing in this file runs inside a rollout.
"""

from __future__ import annotations

import numpy as np

from flexjax.params import LinkParams, ModalParams

__all__ = [
    "exact_roots",
    "paper_roots",
    "mode_roots",
    "shape",
    "modal_integrals",
    "natural_frequencies",
]


def exact_roots(n: int) -> np.ndarray:
    """The first `n` positive roots of tan θ = tanh θ (pinned-free beam), shape (n,)."""
    if n < 1:
        raise ValueError(f"number of roots must be ≥ 1, got {n!r}")
    roots = np.empty(n)
    for j in range(n):
        # tanh θ = 1 to double precision beyond θ ≈ 19, so Newton on
        # h(θ) = sin θ − tanh θ cos θ from (j + 1.25)π converges in a few steps.
        theta = (j + 1.25) * np.pi
        for _ in range(50):
            th = np.tanh(theta)
            h = np.sin(theta) - th * np.cos(theta)
            dh = np.cos(theta) * (1 - (1 - th**2)) + th * np.sin(theta)
            step = h / dh
            theta -= step
            if abs(step) < 1e-15 * theta:
                break
        roots[j] = theta
    return roots


def paper_roots(n: int) -> np.ndarray:
    """The paper's approximation θ_j = (j + 0.25)π, j = 1 … n, shape (n,)."""
    if n < 1:
        raise ValueError(f"number of roots must be ≥ 1, got {n!r}")
    return (np.arange(1, n + 1) + 0.25) * np.pi


def mode_roots(modal: ModalParams) -> np.ndarray:
    """θ_j for the configured root kind, shape (r_sim,)."""
    return exact_roots(modal.r_sim) if modal.roots == "exact" else paper_roots(modal.r_sim)


def shape(theta: np.ndarray, x: np.ndarray, link: LinkParams, derivative: int = 0) -> np.ndarray:
    """Y_j(x) of eq. (2) or its `derivative`-th x-derivative (0 … 3).

    theta: (r,); x: (n,) in metres. Returns (n, r).
    """
    theta = np.asarray(theta, dtype=float)[None, :]
    x = np.asarray(x, dtype=float)[:, None]
    length = link.length
    k = theta / length
    arg = k * x
    ratio = np.sin(theta) / np.sinh(theta)
    norm = 1.0 / (np.sqrt(link.mass * length) * np.sin(theta))
    # d^n/dx^n of sin and sinh cycle with period 4 and 2.
    sin_terms = (np.sin(arg), np.cos(arg), -np.sin(arg), -np.cos(arg))
    sinh_terms = (np.sinh(arg), np.cosh(arg))
    if derivative not in (0, 1, 2, 3):
        raise ValueError(f"derivative must be 0 … 3, got {derivative!r}")
    return norm * k**derivative * (sin_terms[derivative] + ratio * sinh_terms[derivative % 2])


def _gauss_legendre(n: int, length: float) -> tuple[np.ndarray, np.ndarray]:
    nodes, weights = np.polynomial.legendre.leggauss(n)
    return (nodes + 1) * length / 2, weights * length / 2


def modal_integrals(theta: np.ndarray, link: LinkParams, points: int = 64) -> dict[str, np.ndarray]:
    """Gauss–Legendre modal integrals on [0, L], each shape (r,).

    modal_mass = ∫ρ_A Y_j², g0 = ∫ρ_A Y_j, g1 = ∫ρ_A x Y_j, curvature = ∫Y_j''².
    """
    x, w = _gauss_legendre(points, link.length)
    y = shape(theta, x, link)
    y2 = shape(theta, x, link, derivative=2)
    rho_a = link.mass_per_length
    return {
        "modal_mass": rho_a * (w @ y**2),
        "g0": rho_a * (w @ y),
        "g1": rho_a * (w @ (x[:, None] * y)),
        "curvature": w @ y2**2,
    }


def natural_frequencies(
    modal: ModalParams, link: LinkParams, theta: np.ndarray, integrals: dict[str, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """ω_j (rad/s) and ζ_j, each shape (r_sim,), for the configured frequency model."""
    r = modal.r_sim
    zeta = np.full(r, modal.zeta_high)
    zeta[0] = modal.zeta1
    if r > 1:
        zeta[1] = modal.zeta2
    if modal.frequencies == "physical":
        omega = np.sqrt(link.bending_stiffness * integrals["curvature"] / integrals["modal_mass"])
        return omega, zeta
    omega = np.empty(r)
    omega[0] = 2 * np.pi * modal.f1
    if r > 1:
        omega[1] = 2 * np.pi * modal.f2
        omega[2:] = omega[1] * (theta[2:] / theta[1]) ** 2
    return omega, zeta

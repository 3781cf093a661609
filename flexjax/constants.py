"""Model constants: the arrays a rollout needs, computed once from `PlantParams`.

`ModelConstants` is a pytree of arrays, so a batch of perturbed plants (domain
randomisation, robustness studies) is a `ModelConstants` with a leading batch axis,
built for instance with `jax.tree.map(lambda *x: jnp.stack(x), *constants_list)`. Per-link arrays have a leading
axis of 3 even though the three links are alike by default, so that each link can be
perturbed on its own.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax import Array

from flexjax._pytree import pytree_dataclass, static_field
from flexjax.modes import modal_integrals, mode_roots, natural_frequencies, shape
from flexjax.params import PlantParams

__all__ = ["ModelConstants", "model_constants", "patch_matrix"]

N_LINKS = 3


def patch_matrix(theta: np.ndarray, centers, length: float, link) -> np.ndarray:
    """A of eq. (18): A[k, j] = Y_j'(x_k + l/2) − Y_j'(x_k − l/2), shape (m, r)."""
    centers = np.asarray(centers, dtype=float)
    right = shape(theta, centers + length / 2, link, derivative=1)
    left = shape(theta, centers - length / 2, link, derivative=1)
    return right - left


@pytree_dataclass
class ModelConstants:
    """Arrays of the plant, for 3 links, r = r_sim modes and m patches per link."""

    omega: Array  # (3, r) natural frequencies, rad/s
    zeta: Array  # (3, r) damping ratios
    modal_mass: Array  # (3, r) ∫ρ_A Y_j²
    g0: Array  # (3, r) ∫ρ_A Y_j
    g1: Array  # (3, r) ∫ρ_A x Y_j
    sensor_matrix: Array  # (3, m, r) A_s (sensor patch ends)
    actuator_matrix: Array  # (3, m, r) A_a (actuator patch ends)
    sensor_constant: Array  # (3,) λ_s, V/rad
    actuator_constant: Array  # (3,) λ_a, N·m/V
    sensor_gain: Array  # (3, m) per-patch factor on λ_s (1 nominal)
    actuator_gain: Array  # (3, m) per-patch factor on λ_a (1 nominal)
    patch_shapes: Array  # (3, m, r) Y_j at the patch centres
    tip_shapes: Array  # (3, r) Y_j(L), the platform joint, where every mode is non-zero
    probe_shapes: Array  # (3, r) Y_j at 3L/4, the paper's probe (reproduction only)
    guide_angle: Array  # (3,) α_i, rad
    v_saturation: Array  # () amplifier limit, V
    dt: float = static_field()
    substeps: int = static_field()

    @property
    def r_sim(self) -> int:
        return self.omega.shape[-1]

    @property
    def n_patches(self) -> int:
        return self.sensor_matrix.shape[-2]


def model_constants(params: PlantParams, dtype=None) -> ModelConstants:
    """Build the constants of `params` (NumPy float64, cast to `dtype` at the end).

    `dtype` defaults to JAX's default float type (float64 only when the user has
    enabled x64).
    """
    link, patches, modal = params.link, params.patches, params.modal
    theta = mode_roots(modal)
    integrals = modal_integrals(theta, link, modal.quadrature_points)
    omega, zeta = natural_frequencies(modal, link, theta, integrals)
    a_s = patch_matrix(theta, patches.centers, patches.sensor_length, link)
    a_a = patch_matrix(theta, patches.centers, patches.actuator_length, link)
    patch_shapes = shape(theta, np.asarray(patches.centers), link)
    probe = shape(theta, np.array([0.75 * link.length]), link)[0]
    tip = shape(theta, np.array([link.length]), link)[0]

    def per_link(x: np.ndarray) -> np.ndarray:
        return np.broadcast_to(x, (N_LINKS, *np.shape(x)))

    def arr(x) -> Array:
        return jnp.asarray(np.asarray(x, dtype=np.float64), dtype=dtype)

    return ModelConstants(
        omega=arr(per_link(omega)),
        zeta=arr(per_link(zeta)),
        modal_mass=arr(per_link(integrals["modal_mass"])),
        g0=arr(per_link(integrals["g0"])),
        g1=arr(per_link(integrals["g1"])),
        sensor_matrix=arr(per_link(a_s)),
        actuator_matrix=arr(per_link(a_a)),
        sensor_constant=arr(per_link(patches.sensor_constant)),
        actuator_constant=arr(per_link(patches.actuator_constant)),
        sensor_gain=arr(per_link(np.asarray(patches.sensor_gains))),
        actuator_gain=arr(per_link(np.asarray(patches.actuator_gains))),
        patch_shapes=arr(per_link(patch_shapes)),
        tip_shapes=arr(per_link(tip)),
        probe_shapes=arr(per_link(probe)),
        guide_angle=arr(params.geometry.guide_angles),
        v_saturation=arr(params.v_saturation),
        dt=float(params.dt),
        substeps=params.substeps,
    )

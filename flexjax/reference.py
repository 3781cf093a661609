"""NumPy and SciPy integrations of the same plant equations, for the benchmark.

These are what a user without flexjax would write: a vectorised RK4 in NumPy (batch
axis last) and SciPy's DOP853 restarted at every control sample with the held voltage.
They share the model constants and the closed-loop law with the JAX plant, so their
throughput can be compared step for step (`flexjax.bench`).
"""

from __future__ import annotations

import numpy as np

from flexjax.constants import ModelConstants
from flexjax.control.modal import ModalGains
from flexjax.kinematics import joint_motion
from flexjax.params import Geometry

__all__ = ["ReferencePlant", "rigid_force_table"]


def rigid_force_table(trajectory, geometry: Geometry, constants: ModelConstants, times) -> tuple:
    """Rigid-motion force per unit modal mass (len(times), 3, r) and β̇² (len(times), 3)."""
    motion = joint_motion(trajectory, geometry, np.asarray(times))
    alpha = np.asarray(constants.guide_angle)
    slider = np.asarray(motion.rho_dd) * np.sin(alpha - np.asarray(motion.beta))
    g0, g1, m = (np.asarray(x) for x in (constants.g0, constants.g1, constants.modal_mass))
    force = -(slider[..., None] * g0 + np.asarray(motion.beta_dd)[..., None] * g1) / m
    return force, np.asarray(motion.beta_d) ** 2


class ReferencePlant:
    """The plant of MODEL.md §4 with modal feedback, as plain NumPy arrays."""

    def __init__(self, constants: ModelConstants, gains: ModalGains):
        as_np = lambda x: np.asarray(x, dtype=np.float64)  # noqa: E731
        self.omega2 = as_np(constants.omega) ** 2  # (3, r)
        self.damping = 2 * as_np(constants.zeta) * as_np(constants.omega)
        self.sensor = as_np(constants.sensor_constant)[:, None, None] * as_np(
            constants.sensor_matrix
        )
        self.actuator = as_np(constants.actuator_constant)[:, None, None] * as_np(
            constants.actuator_matrix
        )
        self.modal_mass = as_np(constants.modal_mass)
        self.v_saturation = float(constants.v_saturation)
        self.filter = as_np(gains.filter)
        self.synthesizer = as_np(gains.synthesizer)
        self.gain_q = as_np(gains.g_q * gains.modal_mass)
        self.gain_v = as_np(gains.g_v * gains.modal_mass)

    def control_force(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Held actuator force per unit modal mass from the state at a sample; q, v: (3, r, ...)."""
        v_s = np.einsum("lmr,lr...->lm...", self.sensor, q)
        v_s_rate = np.einsum("lmr,lr...->lm...", self.sensor, v)
        q_hat = np.einsum("lkm,lm...->lk...", self.filter, v_s)
        q_hat_dot = np.einsum("lkm,lm...->lk...", self.filter, v_s_rate)
        extra = (1,) * (q.ndim - 2)
        force = (
            -self.gain_q.reshape(*self.gain_q.shape, *extra) * q_hat
            - self.gain_v.reshape(*self.gain_v.shape, *extra) * q_hat_dot
        )
        volts = np.clip(
            np.einsum("lmk,lk...->lm...", self.synthesizer, force),
            -self.v_saturation,
            self.v_saturation,
        )
        modal_force = np.einsum("lmr,lm...->lr...", self.actuator, volts)
        return modal_force / self.modal_mass.reshape(*self.modal_mass.shape, *extra)

    def acceleration(self, q, v, held, rigid, beta_d_sq):
        extra = (1,) * (q.ndim - 2)
        w2 = self.omega2.reshape(*self.omega2.shape, *extra)
        c = self.damping.reshape(*self.damping.shape, *extra)
        b2 = beta_d_sq.reshape(*beta_d_sq.shape, 1, *extra)
        f = rigid.reshape(*rigid.shape, *extra)
        return -c * v - (w2 - b2) * q + held + f

    def rk4(self, q, v, dt, force_half_grid, beta_half_grid):
        """RK4 with the controller sampled every step. force_half_grid: (2N + 1, 3, r)
        rigid force at t = k dt/2; q, v: (3, r, B). Returns the final (q, v)."""
        n_steps = (force_half_grid.shape[0] - 1) // 2
        for n in range(n_steps):
            held = self.control_force(q, v)
            f0, f1, f2 = (
                force_half_grid[2 * n],
                force_half_grid[2 * n + 1],
                force_half_grid[2 * n + 2],
            )
            b0, b1, b2 = beta_half_grid[2 * n], beta_half_grid[2 * n + 1], beta_half_grid[2 * n + 2]
            k1q, k1v = v, self.acceleration(q, v, held, f0, b0)
            k2q = v + dt / 2 * k1v
            k2v = self.acceleration(q + dt / 2 * k1q, k2q, held, f1, b1)
            k3q = v + dt / 2 * k2v
            k3v = self.acceleration(q + dt / 2 * k2q, k3q, held, f1, b1)
            k4q = v + dt * k3v
            k4v = self.acceleration(q + dt * k3q, k4q, held, f2, b2)
            q = q + dt / 6 * (k1q + 2 * k2q + 2 * k3q + k4q)
            v = v + dt / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        return q, v

    def scipy_dop853(
        self,
        q,
        v,
        period,
        n_samples,
        times,
        force,
        beta_d_sq,
        state_scale,
        rtol=1e-8,
        atol_factor=1e-12,
    ):
        """One rollout (q, v: (3, r)) with DOP853 restarted at each control sample.

        The rigid force is interpolated linearly in the table (`times`, `force`,
        `beta_d_sq`), the cheapest continuous forcing a SciPy user could write.
        `state_scale` (2·3·r,) sets atol = `atol_factor` × scale per component.
        """
        from scipy.integrate import solve_ivp

        shape, size = q.shape, q.size
        table = np.concatenate([force.reshape(force.shape[0], -1), beta_d_sq], axis=1)
        t0, dt_table = times[0], times[1] - times[0]

        def rhs(t, y, held):
            position = min(max((t - t0) / dt_table, 0.0), len(times) - 1.000001)
            k = int(position)
            row = table[k] + (position - k) * (table[k + 1] - table[k])
            qq, vv = y[:size].reshape(shape), y[size:].reshape(shape)
            f, b = row[:size].reshape(shape), row[size:]
            return np.concatenate([vv.ravel(), self.acceleration(qq, vv, held, f, b).ravel()])

        y = np.concatenate([q.ravel(), v.ravel()])
        atol = atol_factor * np.asarray(state_scale)
        for n in range(n_samples):
            held = self.control_force(y[:size].reshape(shape), y[size:].reshape(shape))
            sol = solve_ivp(
                rhs,
                (n * period, (n + 1) * period),
                y,
                method="DOP853",
                rtol=rtol,
                atol=atol,
                args=(held,),
            )
            y = sol.y[:, -1]
        return y[:size].reshape(shape), y[size:].reshape(shape)

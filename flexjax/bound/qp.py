"""The QP of one member: the bound of MODEL.md §7 at each effort weight, and its
certified floor.

For one member — its plant `constants`, its `drive` (the rigid forcing per plant step)
and its initial state q₀ — and an effort weight e > 0, the bound is

    min over V of  J_e(V) = loss_vib(V) + e ΣV²,   |V| ≤ V_sat,

where

- V is the applied voltage sequence, (N_c, 3, m): V[p, l, k] is held on patch k of link l
  over control period p (zero-order hold, exactly as `flexjax.loop.control_step` applies
  its saturated command);
- loss_vib(V) is the objective with effort and saturation weights 0
  (`ObjectiveWeights.vibration_only`) summed on the plant grid as the kernel sums it,
  c(t_j)·dt at the start of every plant step j. It equals Σ `record_cost` of a
  `flexjax.rollout` of `voltage_schedule(V)` with `weights.vibration_only()` to round-off
  (`replay_loss_vib`; tests/flexjax/test_bound.py checks 1e−10);
- ΣV² = Σ_{p,l,k} V[p, l, k]² sums over all N_c periods, 3 links and m patches (V²).
  The budget of a run is its RMS applied voltage over the periods and patches,

      v_rms = sqrt(ΣV² / n),   n = 3 m N_c   (`Front.n_values`),

  so ΣV² = n v_rms², and the effort term e ΣV² = e n v_rms². Every period lasts T_c, so
  this is also the time RMS over the run [0, N_c T_c). (`flexjax.metrics.rollout_metrics`
  computes its `v_rms` from a record whose last row "holds for no time": it leaves out
  the last period and divides by (N_c − 1) T_c. The two agree when the last period's
  voltage is the run's mean square, and differ by O(1/N_c) otherwise.)

Method: the problem is a convex QP per link
-----------------------------------------
Under KED the links are decoupled and the plant is affine in V, so
loss_vib = Σ_l loss_l with, per link l and V_l ∈ R^{N_c m} (V_l[p m + k] = V[p, l, k]),

    loss_l(V_l) = ½ V_lᵀ H_l V_l + g_lᵀ V_l + c_l,         c_l = loss_l(0).

`quadratic` builds (H_l, g_l, c_l) exactly, from the project's own kernel:

1. The member's period maps (`flexjax.member_problem`): per link and control period p,
   the exact affine map of `control_step` and its exact quadratic cost about the
   uncontrolled trajectory x^f_p,
       x_{p+1} = x^f_{p+1} + Ā_p δx_p + B̄_p V_p,
       C_p = C^f_p + [gx_p; gv_p]ᵀ [δx_p; V_p] + ½ [δx_p; V_p]ᵀ [[Hxx, Hxv], [Hvx, Hvv]]_p [δx_p; V_p].
   (The trajectory enters H only through β̇² in Ā_p and through the phase weights of
   the cost: H barely depends on the trajectory, but it is built exactly, per member,
   not shared. g and c carry the rigid forcing and q₀.) `MemberQP.n_values` and
   `loss_vib_none` are the `MemberProblem`'s.
2. With the response X_t = ∂x_t/∂V (2r × N_c m, causal: block p ≠ 0 only for t > p)
   and the backward recursions
       P_t = Hxx_t + Ā_tᵀ P_{t+1} Ā_t,   λ_t = gx_t + Ā_tᵀ λ_{t+1},   P_{N_c} = 0, λ_{N_c} = 0,
   the blocks (m × m) of H_l for p < q and the gradient blocks are
       H_pq = X_q^{pᵀ} Hxv_q + X_{q+1}^{pᵀ} P_{q+1} B̄_q,   H_qq = Hvv_q + B̄_qᵀ P_{q+1} B̄_q,
       g_p = gv_p + B̄_pᵀ λ_{p+1},                          c_l = Σ_p C^f_p,
   built by one forward sweep that carries X (O(N_c² m r²) flops, memory H itself).
   This is exact (it is the Hessian of the kernel's cost, not of a model of it) and
   cheaper than Hessian–vector products through the rollout; the eigendecomposition
   dominates the cost (measurements: `docs/benchmark.md`).

Optimum. With one eigendecomposition H_l = U Λ Uᵀ per link (`MemberQP.eigen`) and
ĝ = Uᵀ g_l, for every e at the cost of a matrix–vector product,

    V_l*(e) = −(H_l + 2e I)⁻¹ g_l = −U (ĝ / (λ + 2e))        (the Hessian of e ΣV² is 2e I),
    loss_l(V*) = c_l − Σ ĝ²/(λ + 2e) + ½ Σ λ ĝ²/(λ + 2e)²,   ΣV_l*² = Σ ĝ²/(λ + 2e)².

Where a link's unconstrained optimum exceeds V_sat, the box-constrained QP of that link
is solved by a projected Newton method (Bertsekas 1982: Newton on the free variables,
scaled gradient on the ε-active ones, Armijo search along the projection arc; reduced
systems through the eigendecomposition and a Schur complement when few variables are
fixed, by Cholesky otherwise), pure NumPy. Its KKT residual is reported as the relative
norm of the projected gradient, ‖π(V)‖ / ‖∇J_e(0)‖, with π_i = ∇_i J_e where the bound is
not active, min(∇_i J_e, 0) at −V_sat and max(∇_i J_e, 0) at +V_sat.

Certified lower bounds. `Front.lower[k]` ≤ min J_{e_k} (up to round-off, about 1e−12
relative): the Lagrangian dual value of the box QP at the multipliers read from the
solution's gradient (the unconstrained minimum when the box does not bind; both are
lower bounds of the boxed minimum). So for every V in the box,
loss_vib(V) ≥ lower_k − e_k ΣV², and at any budget b (v_rms)

    loss_vib ≥ floor_at(b) = max(0, max_k (lower_k − e_k n b²))     (`Front.floor_at`),

the supporting lines L ≥ L_k − μ_k (s − s_k) of MODEL.md §7 with s = ΣV², μ_k = e_k and
L_k + e_k s_k = lower_k. (Linear interpolation between sweep points would lie above the
front.) For a set (`flexjax.bound.sweep.set_floor`) the same holds for the mean score
against the pooled budget.

Scope: the feasible set is voltages held per control period of `constants` (the
comparison's T_c) on the member's plant, with noise-free knowledge of everything; no
clip and no penalty. The QP algebra runs in float64 NumPy; the per-period maps are
computed in the dtype of `constants` (float32 members are exact only to float32). The
library never changes JAX's configuration: enable x64 for reference-quality bounds.

The sweep of a set over efforts and the disk cache are `flexjax.bound.sweep` and
`flexjax.bound.cache`.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from flexjax.constants import ModelConstants
from flexjax.drive import Drive
from flexjax.loop import Measurement
from flexjax.member_problem import MemberProblem, member_problem
from flexjax.objective import DEFAULT_WEIGHTS, ObjectiveWeights
from flexjax.plant import PlantState
from flexjax.rollout import record_cost, rollout

__all__ = [
    "N_LINKS",
    "BoxSolution",
    "Eigen",
    "Front",
    "MemberQP",
    "as_efforts",
    "quadratic",
    "replay_loss_vib",
    "voltage_schedule",
]

N_LINKS = 3


# ---------------------------------------------------------------------------------------
# replay: held voltages through the kernel


def voltage_schedule(params: Array, state: Array, measurement: Measurement) -> tuple[Array, Array]:
    """A `flexjax.loop.Controller` that replays a voltage sequence: `params` (N_c, 3, m),
    `state` the sample index (an integer (), start at 0). Returns params[state] and
    state + 1, whatever is measured (open loop)."""
    return params[state].astype(measurement.v_sensor.dtype), state + 1


@functools.partial(jax.jit, static_argnames=("weights",))
def _replay_costs(constants, drive, voltages, initial_state, weights):
    result = rollout(
        constants, drive, voltage_schedule, voltages, jnp.zeros((), jnp.int32), initial_state,
        record_cost, weights=weights.vibration_only(),
    )  # fmt: skip
    return result.recorded


def replay_loss_vib(
    constants: ModelConstants,
    drive: Drive,
    voltages: Array,
    initial_state: PlantState | None = None,
    weights: ObjectiveWeights = DEFAULT_WEIGHTS,
) -> float:
    """loss_vib of `voltages` (N_c, 3, m) held per period, by `flexjax.rollout`: Σ of the
    period costs (`record_cost`) with `weights.vibration_only()`. The rollout saturates at
    `constants.v_saturation`, so this is the QP's loss_vib where |V| ≤ V_sat."""
    costs = _replay_costs(constants, drive, jnp.asarray(voltages), initial_state, weights)
    return float(jnp.sum(costs))


# ---------------------------------------------------------------------------------------
# the quadratic


def _links_to_full(v: np.ndarray, n_samples: int, m: int) -> np.ndarray:
    """(3, N_c m) → (N_c, 3, m)."""
    return np.asarray(v).reshape(v.shape[:-2] + (N_LINKS, n_samples, m)).swapaxes(-3, -2)


def _full_to_links(v: np.ndarray) -> np.ndarray:
    """(..., N_c, 3, m) → (..., 3, N_c m)."""
    v = np.asarray(v, dtype=np.float64)
    n_samples, links, m = v.shape[-3:]
    return v.swapaxes(-3, -2).reshape(v.shape[:-3] + (links, n_samples * m))


def _assemble(problem: MemberProblem):
    """H (3, n, n), g (3, n), c (3,) from the period maps (module docstring, 2.)."""
    a_bar, b_bar = problem.a, problem.b  # (N_c, 3, s, s), (N_c, 3, s, m)
    s = a_bar.shape[-1]
    m = problem.n_patches
    n_samples = problem.n_samples
    n = n_samples * m
    hess = problem.hess
    hxx, hxv, hvv = hess[..., :s, :s], hess[..., :s, s:], hess[..., s:, s:]
    gx, gv = problem.grad[..., :s], problem.grad[..., s:]
    a_t = np.swapaxes(a_bar, -1, -2)

    p_next = np.zeros((N_LINKS, s, s))
    lam_next = np.zeros((N_LINKS, s))
    p_after = np.empty((n_samples, N_LINKS, s, s))  # P_{t+1}
    lam_after = np.empty((n_samples, N_LINKS, s))  # λ_{t+1}
    for t in range(n_samples - 1, -1, -1):
        p_after[t], lam_after[t] = p_next, lam_next
        p_next = hxx[t] + a_t[t] @ p_next @ a_bar[t]
        p_next = 0.5 * (p_next + np.swapaxes(p_next, -1, -2))
        lam_next = gx[t] + np.einsum("lij,lj->li", a_t[t], lam_next)
    g_blocks = gv + np.einsum("tlsm,tls->tlm", b_bar, lam_after)  # (N_c, 3, m)
    gradient = np.ascontiguousarray(np.swapaxes(g_blocks, 0, 1).reshape(N_LINKS, n))

    hessian = np.zeros((N_LINKS, n, n))
    response = np.zeros((N_LINKS, s, n))  # X_q: ∂x_q/∂V, columns of periods < q
    for q in range(n_samples):
        lo, hi = q * m, (q + 1) * m
        w = p_after[q] @ b_bar[q]  # (3, s, m)
        if q:
            x_q = response[:, :, :lo]
            x_next = a_bar[q] @ x_q
            hessian[:, :lo, lo:hi] = np.swapaxes(x_q, 1, 2) @ hxv[q] + np.swapaxes(x_next, 1, 2) @ w
            response[:, :, :lo] = x_next
        hessian[:, lo:hi, lo:hi] = hvv[q] + np.swapaxes(b_bar[q], 1, 2) @ w
        response[:, :, lo:hi] = b_bar[q]
    for link in range(N_LINKS):  # the upper triangle is built (and the diagonal blocks): mirror
        upper = np.triu(hessian[link])
        hessian[link] = upper
        hessian[link] += np.triu(upper, 1).T
    return hessian, gradient, problem.cost.sum(axis=0)


@dataclasses.dataclass(frozen=True, eq=False)
class Eigen:
    """H_l = U diag(λ) Uᵀ per link: values (3, n) ascending, vectors (3, n, n), and the
    gradient in the eigenbasis ĝ = Uᵀ g (3, n)."""

    values: np.ndarray
    vectors: np.ndarray
    g_hat: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class BoxSolution:
    """The box-constrained optimum of one link (`MemberQP.solve_box`)."""

    voltages: np.ndarray  # (N_c m,) V_l
    kkt: float  # ‖π(V)‖ / ‖∇J_e(0)‖, the relative projected gradient
    lower: float  # the Lagrangian dual value: a certified lower bound of min J_e (link)
    iterations: int
    n_active: int  # entries at ±V_sat


@dataclasses.dataclass(frozen=True, eq=False)
class MemberQP:
    """loss_vib(V) = Σ_l ½ V_lᵀ H_l V_l + g_lᵀ V_l + c_l of one member (module docstring).

    V_l ∈ R^{n}, n = N_c m, V_l[p m + k] = V[p, l, k] for the voltages V (N_c, 3, m).
    """

    problem: MemberProblem  # the member's period maps, which H, g, c are assembled from
    hessian: np.ndarray  # (3, n, n) H_l, symmetric positive semi-definite
    gradient: np.ndarray  # (3, n) g_l
    constant: np.ndarray  # (3,) c_l = loss_l(0); Σ c_l = loss_vib of no control
    v_saturation: float  # V_sat of the member's constants, V

    @property
    def n_samples(self) -> int:
        """N_c."""
        return self.problem.n_samples

    @property
    def n_patches(self) -> int:
        """m."""
        return self.problem.n_patches

    @property
    def n_values(self) -> int:
        """n = 3 m N_c: the number of voltage values; ΣV² = n v_rms² (`MemberProblem`)."""
        return self.problem.n_values

    @property
    def loss_vib_none(self) -> float:
        """loss_vib at V = 0 (no control, `MemberProblem.loss_vib_none`)."""
        return self.problem.loss_vib_none

    def to_links(self, voltages) -> np.ndarray:
        """(..., N_c, 3, m) → (..., 3, n)."""
        return _full_to_links(voltages)

    def to_full(self, v_links) -> np.ndarray:
        """(..., 3, n) → (..., N_c, 3, m)."""
        return _links_to_full(np.asarray(v_links), self.n_samples, self.n_patches)

    def link_losses(self, voltages) -> np.ndarray:
        """loss_l of `voltages` (N_c, 3, m), (3,)."""
        v = self.to_links(voltages)
        hv = np.einsum("lij,lj->li", self.hessian, v)
        return (
            self.constant
            + np.einsum("li,li->l", self.gradient, v)
            + 0.5 * np.einsum("li,li->l", v, hv)
        )

    def loss_vib(self, voltages) -> float:
        """loss_vib of `voltages` (N_c, 3, m)."""
        return float(self.link_losses(voltages).sum())

    def objective(self, voltages, effort: float) -> float:
        """J_e = loss_vib + e ΣV² of `voltages` (N_c, 3, m)."""
        v = np.asarray(voltages, np.float64)
        return self.loss_vib(v) + effort * float(np.sum(v**2))

    @functools.cached_property
    def eigen(self) -> Eigen:
        """One eigendecomposition per link (NumPy eigh), computed once and kept."""
        values = np.empty((N_LINKS, self.hessian.shape[-1]))
        vectors = np.empty_like(self.hessian)
        for link in range(N_LINKS):
            values[link], vectors[link] = np.linalg.eigh(self.hessian[link])
        g_hat = np.einsum("lij,li->lj", vectors, self.gradient)
        return Eigen(values=values, vectors=vectors, g_hat=g_hat)

    def _denominator(self, effort: float) -> np.ndarray:
        d = self.eigen.values + 2.0 * effort
        if not (effort > 0 and np.all(d > 0)):
            smallest = float(self.eigen.values.min())
            raise ValueError(
                f"effort e={effort!r} must be > 0 and exceed −λ_min/2 = {-smallest / 2:.3g} "
                "(round-off of H's smallest eigenvalue)"
            )
        return d

    def unconstrained(self, effort: float) -> np.ndarray:
        """V*(e) = −(H_l + 2e I)⁻¹ g_l of every link, (3, n)."""
        y = -self.eigen.g_hat / self._denominator(effort)
        return np.einsum("lij,lj->li", self.eigen.vectors, y)

    def unconstrained_stats(self, effort: float) -> tuple[np.ndarray, np.ndarray]:
        """(loss_l, ΣV_l²) at V*(e), each (3,), from the eigenvalues alone."""
        d = self._denominator(effort)
        gh2 = self.eigen.g_hat**2
        loss = (
            self.constant - np.sum(gh2 / d, -1) + 0.5 * np.sum(self.eigen.values * gh2 / d**2, -1)
        )
        return loss, np.sum(gh2 / d**2, -1)

    def effort_for(self, budget: float) -> float:
        """The effort e whose unconstrained optimum has v_rms = `budget` (V), by bisection
        in log e (the unconstrained ΣV² decreases strictly with e). Useful to place sweep
        points at given budgets; the boxed optimum at that e may spend less."""
        values = self.eigen.values
        top = max(float(values.max()), np.finfo(float).tiny)
        lo = np.log(max(1e-14 * top, -float(values.min())))
        hi = np.log(1e8 * top)
        target = self.n_values * float(budget) ** 2

        def spent(log_e: float) -> float:
            return float(self.unconstrained_stats(float(np.exp(log_e)))[1].sum())

        if not (budget > 0 and spent(lo) > target):
            reach = np.sqrt(spent(lo) / self.n_values)
            raise ValueError(f"budget {budget!r} V is not in (0, {reach:.6g}] V for this member")
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if spent(mid) > target:
                lo = mid
            else:
                hi = mid
            if hi - lo < 1e-13:
                break
        return float(np.exp(0.5 * (lo + hi)))

    def _inverse(self, link: int, effort: float, v: np.ndarray) -> np.ndarray:
        """(H_l + 2e I)⁻¹ v, v (n,) or (n, j)."""
        e = self.eigen
        u = e.vectors[link]
        d = self._denominator(effort)[link]
        return u @ ((u.T @ v) / (d if v.ndim == 1 else d[:, None]))

    def link_gradient(self, link: int, effort: float, v: np.ndarray) -> np.ndarray:
        """∇J_e of link `link` at V_l = v (n,)."""
        return self.hessian[link] @ v + 2.0 * effort * v + self.gradient[link]

    def kkt_residual(self, link: int, effort: float, v: np.ndarray, v_sat: float) -> float:
        """‖π(V_l)‖ / ‖∇J_e(0)‖ (module docstring) of link `link` at V_l = v."""
        return _projected_norm(self.link_gradient(link, effort, v), v, v_sat) / max(
            float(np.linalg.norm(self.gradient[link])), np.finfo(float).tiny
        )

    def dual(self, link: int, effort: float, v: np.ndarray, v_sat: float) -> float:
        """The Lagrangian dual value of link `link`'s box QP at the multipliers read from the
        gradient at V_l = v: ν_i = −∇_i J_e where v_i sits at a bound with the multiplier's
        sign, else 0; dual = c_l − ½ (g + ν)ᵀ (H + 2e I)⁻¹ (g + ν) − V_sat ‖ν‖₁ ≤ min J_e."""
        grad = self.link_gradient(link, effort, v)
        at_top = (v >= v_sat * (1 - 1e-12)) & (grad < 0)
        at_bottom = (v <= -v_sat * (1 - 1e-12)) & (grad > 0)
        nu = np.where(at_top | at_bottom, -grad, 0.0)
        b = self.gradient[link] + nu
        return float(
            self.constant[link]
            - 0.5 * b @ self._inverse(link, effort, b)
            - v_sat * np.abs(nu).sum()
        )

    def solve_box(
        self,
        link: int,
        effort: float,
        v_sat: float | None = None,
        start: np.ndarray | None = None,
        tol: float = 1e-11,
        max_iter: int = 200,
    ) -> BoxSolution:
        """min ½ vᵀ(H_l + 2e I)v + g_lᵀ v, |v| ≤ V_sat, by projected Newton (module
        docstring) from `start` (n,) (default: the clipped unconstrained optimum), until
        the relative KKT residual is ≤ `tol` or no step decreases J_e."""
        v_sat = self.v_saturation if v_sat is None else float(v_sat)
        h = self.hessian[link]
        g0 = self.gradient[link]
        diag = np.diag(h) + 2.0 * effort
        if start is None:
            start = self.unconstrained(effort)[link]
        v = np.clip(np.asarray(start, np.float64), -v_sat, v_sat)
        scale = max(float(np.linalg.norm(g0)), np.finfo(float).tiny)
        eps0 = 1e-3 * v_sat
        iterations = 0
        while iterations < max_iter:
            iterations += 1
            hv = h @ v
            grad = hv + 2.0 * effort * v + g0
            if _projected_norm(grad, v, v_sat) / scale <= tol:
                break
            width = float(np.linalg.norm(v - np.clip(v - grad / diag, -v_sat, v_sat)))
            eps = min(eps0, width)
            fixed = ((v <= -v_sat + eps) & (grad > 0)) | ((v >= v_sat - eps) & (grad < 0))
            free = ~fixed
            step = np.zeros_like(v)
            step[fixed] = -grad[fixed] / diag[fixed]
            step[free] = -self._reduced_solve(link, effort, free, grad)
            alpha, moved = 1.0, False
            for _ in range(60):
                trial = np.clip(v + alpha * step, -v_sat, v_sat)
                delta = trial - v
                change = grad @ delta + 0.5 * delta @ (h @ delta) + effort * (delta @ delta)
                expected = -alpha * (grad[free] @ step[free]) - grad[fixed] @ delta[fixed]
                if change <= -1e-4 * expected and change < 0:
                    moved = True
                    break
                alpha *= 0.5
            if not moved:
                break
            v = trial
        kkt = self.kkt_residual(link, effort, v, v_sat)
        n_active = int(np.sum(np.abs(v) >= v_sat * (1 - 1e-12)))
        return BoxSolution(
            voltages=v, kkt=kkt, lower=self.dual(link, effort, v, v_sat),
            iterations=iterations, n_active=n_active,
        )  # fmt: skip

    def _reduced_solve(self, link: int, effort: float, free: np.ndarray, rhs: np.ndarray):
        """(A_FF)⁻¹ rhs_F, A = H_l + 2e I, F = `free`: by the Schur complement of the
        inverse (from the eigendecomposition) when few variables are fixed, by Cholesky
        of A_FF otherwise."""
        fixed = ~free
        n_fixed = int(fixed.sum())
        if n_fixed == 0:
            return self._inverse(link, effort, rhs)
        if n_fixed <= free.size // 4:
            padded = np.where(free, rhs, 0.0)
            z = self._inverse(link, effort, padded)
            columns = np.zeros((free.size, n_fixed))
            columns[np.flatnonzero(fixed), np.arange(n_fixed)] = 1.0
            s_c = self._inverse(link, effort, columns)  # (n, k) columns C of A⁻¹
            y = z - s_c @ np.linalg.solve(s_c[fixed], z[fixed])
            return y[free]
        a = self.hessian[link][np.ix_(free, free)]
        a[np.diag_indices_from(a)] += 2.0 * effort
        chol = np.linalg.cholesky(a)
        return np.linalg.solve(chol.T, np.linalg.solve(chol, rhs[free]))

    def front(
        self,
        efforts: Sequence[float],
        v_saturation: float | None = None,
        box: bool = True,
        tol: float = 1e-11,
    ) -> Front:
        """The bound at every effort e_k (`Front`). Per e and link: the unconstrained
        optimum; where it exceeds V_sat (and `box`), the box QP (`solve_box`). With
        `box=False` the points are the unconstrained optimum (a lower bound of the boxed
        one, not necessarily feasible)."""
        efforts = as_efforts(efforts)
        v_sat = self.v_saturation if v_saturation is None else float(v_saturation)
        k = efforts.size
        loss = np.empty(k)
        sum_sq = np.empty(k)
        peak = np.empty(k)
        lower = np.empty(k)
        kkt = np.empty(k)
        n_active = np.zeros(k, dtype=np.int64)
        voltages = np.empty((k, self.n_samples, N_LINKS, self.n_patches))
        for i, e in enumerate(efforts):
            v = self.unconstrained(e)
            link_loss, _ = self.unconstrained_stats(e)
            link_lower = link_loss + e * np.sum(v**2, -1)
            num = 0.0
            for link in range(N_LINKS):
                if box and np.abs(v[link]).max() > v_sat:
                    sol = self.solve_box(link, e, v_sat, start=v[link], tol=tol)
                    v[link] = sol.voltages
                    link_lower[link] = sol.lower
                    n_active[i] += sol.n_active
                grad = self.link_gradient(link, e, v[link])
                num += _projected_norm(grad, v[link], v_sat if box else np.inf) ** 2
            full = self.to_full(v)
            voltages[i] = full
            loss[i] = self.loss_vib(full)
            sum_sq[i] = float(np.sum(v**2))
            peak[i] = float(np.abs(v).max())
            lower[i] = float(link_lower.sum())
            kkt[i] = np.sqrt(num) / max(float(np.linalg.norm(self.gradient)), np.finfo(float).tiny)
        return Front(
            efforts=efforts, loss_vib=loss, sum_sq=sum_sq, v_rms=np.sqrt(sum_sq / self.n_values),
            v_peak=peak, objective=loss + efforts * sum_sq, lower=lower, kkt=kkt,
            n_active=n_active, voltages=voltages, loss_vib_none=self.loss_vib_none,
            n_values=self.n_values, v_saturation=v_sat if box else float("inf"),
        )  # fmt: skip


def _projected_norm(grad: np.ndarray, v: np.ndarray, v_sat: float) -> float:
    pg = np.where(v <= -v_sat, np.minimum(grad, 0.0), grad)
    pg = np.where(v >= v_sat, np.maximum(grad, 0.0), pg)
    return float(np.linalg.norm(pg))


def as_efforts(efforts) -> np.ndarray:
    """`efforts` as a (K,) float64 array of finite values > 0 (K ≥ 1); raises otherwise."""
    e = np.atleast_1d(np.asarray(efforts, dtype=np.float64))
    if e.ndim != 1 or e.size == 0 or not np.all(np.isfinite(e) & (e > 0)):
        raise ValueError(f"efforts must be a non-empty list of finite values > 0, got {efforts!r}")
    return e


def quadratic(
    constants: ModelConstants,
    drive: Drive,
    initial_state: PlantState | None = None,
    weights: ObjectiveWeights = DEFAULT_WEIGHTS,
    check: bool = True,
) -> MemberQP:
    """The exact per-link quadratic of loss_vib for one member (module docstring).

    Args:
        constants: the member's plant (one plant: no batch axis).
        drive: its rigid forcing, leaves (N, ...) with N = N_c · substeps plant steps.
        initial_state: q₀, q̇₀ (3, r) (None: at rest).
        (Member b of a harness set s: `s.member(b)`, `jax.tree.map(lambda x: x[b],
        suite.drives[s.name])` and, unless None, `jax.tree.map(lambda x: x[b],
        s.initial_state)`.)
        weights: the objective; its effort and saturation weights are ignored
            (`vibration_only`).
        check: compare loss_vib of one random held voltage sequence with
            `replay_loss_vib` (one rollout) and raise `RuntimeError` if they disagree
            beyond round-off (1e−9 relative in float64, 1e−4 in float32).

    Returns a `MemberQP` with H (3, n, n), g (3, n), c (3,), n = N_c m.
    """
    problem = member_problem(constants, drive, initial_state, weights)
    hessian, gradient, constant = _assemble(problem)
    qp = MemberQP(
        problem=problem,
        hessian=hessian,
        gradient=gradient,
        constant=constant,
        v_saturation=float(constants.v_saturation),
    )
    if check:
        _check_against_rollout(qp, constants, drive, initial_state, weights)
    return qp


def _check_against_rollout(qp: MemberQP, constants, drive, initial_state, weights) -> None:
    """Raise unless the QP's loss_vib of random held voltages (inside the box, seeded)
    equals the rollout's (1e−9 relative in float64, 1e−4 otherwise)."""
    rng = np.random.default_rng(0)
    scale = 0.5 * min(qp.v_saturation, 100.0)
    v = rng.uniform(-scale, scale, size=(qp.n_samples, N_LINKS, qp.n_patches))
    want = replay_loss_vib(constants, drive, v, initial_state, weights)
    got = qp.loss_vib(v)
    tol = 1e-9 if constants.omega.dtype == np.float64 else 1e-4
    if not abs(got - want) <= tol * max(abs(want), np.finfo(float).tiny):
        raise RuntimeError(
            f"the bound's quadratic disagrees with the rollout at random voltages: "
            f"{got!r} against {want!r} (relative {abs(got - want) / abs(want):.3g} > {tol:g}); "
            "the per-period maps were miscomputed (a compiler problem?)"
        )


# ---------------------------------------------------------------------------------------
# the front of a member: the optimum at several efforts


@dataclasses.dataclass(frozen=True, eq=False)
class Front:
    """The bound of one member at the efforts e_k, k < K (module docstring).

    loss_vib[k] and the budget (sum_sq, v_rms, v_peak) of the optimal voltages
    voltages[k]; objective = loss_vib + e ΣV²; lower ≤ min J_{e_k} (certified);
    kkt the relative projected-gradient norm of the whole member's problem;
    n_active the number of voltage values at ±V_sat.
    """

    efforts: np.ndarray  # (K,) e_k, 1/V²
    loss_vib: np.ndarray  # (K,)
    sum_sq: np.ndarray  # (K,) ΣV², V²
    v_rms: np.ndarray  # (K,) sqrt(ΣV² / n), V
    v_peak: np.ndarray  # (K,) max |V|, V
    objective: np.ndarray  # (K,) loss_vib + e ΣV²
    lower: np.ndarray  # (K,) certified lower bound of min J_e
    kkt: np.ndarray  # (K,)
    n_active: np.ndarray  # (K,) int
    voltages: np.ndarray  # (K, N_c, 3, m), V
    loss_vib_none: float  # loss_vib of no control
    n_values: int  # n = 3 m N_c
    v_saturation: float  # the box, V (inf: unconstrained)
    cached: bool = False  # read from the cache

    def floor_at(self, budget) -> np.ndarray | float:
        """The certified lower bound of loss_vib at RMS budget `budget` (V, any shape):
        max(0, max_k (lower_k − e_k n b²)), the supporting lines of the sweep points."""
        b = np.asarray(budget, dtype=np.float64)
        s = self.n_values * b[..., None] ** 2
        out = np.maximum(0.0, np.max(self.lower - self.efforts * s, axis=-1))
        return float(out) if out.ndim == 0 else out

    def score(self) -> np.ndarray:
        """loss_vib / loss_vib of no control, (K,)."""
        return self.loss_vib / self.loss_vib_none

    _ARRAYS = ("efforts", "loss_vib", "sum_sq", "v_rms", "v_peak", "objective", "lower",
               "kkt", "n_active", "voltages")  # fmt: skip

    def to_arrays(self) -> dict[str, np.ndarray]:
        out = {name: np.asarray(getattr(self, name)) for name in self._ARRAYS}
        for name in ("loss_vib_none", "n_values", "v_saturation"):
            out[name] = np.asarray(getattr(self, name))
        return out

    @classmethod
    def from_arrays(cls, arrays, cached: bool = False) -> Front:
        kw = {name: np.asarray(arrays[name]) for name in cls._ARRAYS}
        return cls(
            **kw, loss_vib_none=float(arrays["loss_vib_none"]), n_values=int(arrays["n_values"]),
            v_saturation=float(arrays["v_saturation"]), cached=cached,
        )  # fmt: skip

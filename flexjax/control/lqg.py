"""LQG with preview: the optimal causal controller of the nominal linear modal plant, per
link, at the control period T_c (MODEL.md §6 "Feedforward and preview", §7).

Model (per link l, exact over one control period of the kernel, plant at rest)
-------------------------------------------------------------------------------
State x = (q_1 … q_r, q̇_1 … q̇_r) (2r,) of the first r modes (default r = r_sim, all
simulated modes: then the model *is* the kernel's period map, which a test checks to
1e−10; r < r_sim gives the reduced model of the leading modes — exact for them, since the
modes are decoupled at rest — and leaves spillover to the other modes). Voltages V (m,)
are held over the period (zero-order hold), the rigid forcing is known from the plan:

    x_{n+1} = A x_n + B V_n + w_n,        y_n = C x_n + v_n,   v_n ~ N(0, σ² I_m),

- A (2r, 2r), B (2r, m): ∂x_{n+1}/∂(x_n, V_n) of one `flexjax.loop.control_step` period
  (k plant steps) at rest (β̇² = 0), from `flexjax.member_problem.period_maps`
  (forward-mode derivatives of the kernel itself: exact, the map is affine);
- w_n (2r,): the response at t_{n+1}, from rest, to the rigid forcing of period n, i.e.
  Σ_{i<k} Φ^{k−1−i} (dq, dv)_{nk+i} with Φ the exact plant step and (dq, dv) the drive's
  increments (`flexjax.drive.rigid_drive` of the plan). The explicit centrifugal term
  β̇² q of the kernel is left out of the model (β̇² is ~1e−5 of ω_1²);
- C = [diag(λ_s g_s) A_s[:, :r], 0] (m, 2r): the sensor voltages of `flexjax.plant`.

Cost (per link, per period) and LQ gain
---------------------------------------
The period's vibration cost of the kernel (`flexjax.objective` with
`vibration_only()`, the deflection at the patch centres and the tip summed as c·dt on
the plant grid) is exactly quadratic in (x_n, V_n): ½ zᵀ H z, z = (x, V), H the Hessian
from `period_maps`, evaluated in the residual phase at the stop (phase weight
`weights.residual`, no settling ramp: a stationary cost). With the effort e ΣV² of the
bound (`flexjax.bound`, e in 1/V² per period and patch):

    ℓ(x, V) = xᵀ Q x + 2 xᵀ N V + Vᵀ R V,   Q = ½ H_xx, N = ½ H_xV, R = ½ H_VV + e I.

(N ≠ 0 and H_VV ≠ 0: the held voltage moves the deflection inside the period.) The
stationary DARE

    S = Aᵀ S A + Q − (Aᵀ S B + N)(R + Bᵀ S B)⁻¹ (Bᵀ S A + Nᵀ)

gives K = (R + Bᵀ S B)⁻¹ (Bᵀ S A + Nᵀ) (m, 2r) and A_cl = A − B K. It is solved here
(`solve_dare`, NumPy float64) by the structured doubling algorithm on the equivalent
problem without cross term, A' = A − B R⁻¹ Nᵀ, Q' = Q − N R⁻¹ Nᵀ (≥ 0 since H ≥ 0 and
R ≥ ½ H_VV).

Preview feedforward
-------------------
For known w_n the value function of the infinite-horizon problem is xᵀ S x + 2 v_nᵀ x +
const, and the Bellman minimisation gives, with G = R + Bᵀ S B,

    V_n = −K x_n − G⁻¹ Bᵀ b_n,   b_n = S w_n + v_{n+1},   v_n = A_clᵀ b_n,

so b_n = Σ_{k≥0} (A_clᵀ)^k S w_{n+k}. The sum is cut at the declared preview P (MODEL.md
§6: at sample n the controller reads the commanded samples n … n+P):

    u_ff,n = −Σ_{k=0}^{P−1} M_k w_{n+k} − M_P w̃_{n+P},   M_k = G⁻¹ Bᵀ (A_clᵀ)^k S   (m, 2r).

w_{n+k} for k < P is the forcing between two previewed samples, taken exact (the planned
motion between its samples). The last term has only sample n+P: w̃_n = Γ f(t_n), the
forcing per unit modal mass at the sample held over the period (Γ below), the rigid
forcing's zero-order hold. So P = 0 uses w̃_n alone, and the preview never reaches past
sample n+P. Rows past the end of the run are zero (the platform has stopped).

Kalman filter
-------------
Process noise: a white modal force per unit modal mass on each of the r modelled modes,
independent, of standard deviation σ_f held over each period (the same zero-order hold
as the voltages): W = σ_f² Γ Γᵀ with Γ (2r, r) the period's input matrix of a force per
unit mass. It stands for the unmodelled forcing (β̇², plan-to-plant mismatch, the modes
beyond r). The stationary prior covariance P solves

    P = A P Aᵀ + W − A P Cᵀ (C P Cᵀ + σ² I)⁻¹ C P Aᵀ,   L = P Cᵀ (C P Cᵀ + σ² I)⁻¹ (2r, m).

The controller, at sample n: the prediction x̂_{n|n−1} = A x̂_{n−1|n−1} +
B clip(V_{n−1}, ±V_sat) + w_{n−1} (w_{n−1} is known at sample n, so the estimator is
causal for every P; x̂_{0|−1} = 0), the update x̂ ← x̂ + L (y_n − C x̂) with the measured
V_s, and V_n = −K x̂ + u_ff,n.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax import Array

from flexjax._pytree import pytree_dataclass, static_field
from flexjax.constants import ModelConstants
from flexjax.drive import Drive, SampledMotion, rigid_drive, rigid_force
from flexjax.loop import Measurement
from flexjax.member_problem import period_maps
from flexjax.objective import DEFAULT_WEIGHTS, ObjectiveWeights
from flexjax.plant import oscillator_transition

__all__ = [
    "DEFAULT_FORCE_NOISE",
    "DEFAULT_SENSOR_NOISE",
    "LQG",
    "LQGModel",
    "LQGState",
    "held_forcing",
    "kalman_gain",
    "lq_gain",
    "lqg",
    "lqg_gains",
    "lqg_model",
    "lqg_params",
    "period_forcing",
    "plan_forcing",
    "solve_dare",
]

N_LINKS = 3
DEFAULT_SENSOR_NOISE = 5e-3  # σ, V (MODEL.md §5: the sensor noise option)
DEFAULT_FORCE_NOISE = 1.0  # σ_f, modal force per unit modal mass (q̈ units), per period


def _mode_index(r_sim: int, r: int) -> np.ndarray:
    """Indices of (q_1 … q_r, q̇_1 … q̇_r) in the kernel's state (q (r_sim), q̇ (r_sim))."""
    return np.concatenate([np.arange(r), r_sim + np.arange(r)])


@pytree_dataclass
class LQGModel:
    """The per-link discrete model and period cost (module docstring), NumPy float64.

    a (3, 2r, 2r), b (3, 2r, m), c (3, m, 2r); gamma (3, 2r, r) the period's input matrix
    of a force per unit modal mass; q (3, 2r, 2r), n (3, 2r, m), r_vib (3, m, m) the
    period cost xᵀ Q x + 2 xᵀ N V + Vᵀ R_vib V (add e I to R_vib for the effort).
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    gamma: np.ndarray
    q: np.ndarray
    n: np.ndarray
    r_vib: np.ndarray
    modes: int = static_field()


def lqg_model(
    constants: ModelConstants, modes: int | None = None, weights: ObjectiveWeights = DEFAULT_WEIGHTS
) -> LQGModel:
    """The exact period model of the first `modes` modes (default r_sim) of the plant
    `constants` at rest (module docstring, "Model" and "Cost").

    Calls `flexjax.member_problem.period_maps` on one period of a drive at rest whose every plant
    step sits at the stop (since_stop = 0: the residual weight, no settling ramp)."""
    r_sim, k = constants.r_sim, constants.substeps
    r = r_sim if modes is None else modes
    if not 1 <= r <= r_sim:
        raise ValueError(f"modes={modes!r} must lie in 1 … r_sim={r_sim}")
    rest = Drive.at_rest(k, constants)
    rest = rest.replace(since_stop=jnp.zeros_like(rest.since_stop))
    zeros = jnp.zeros_like(constants.omega)
    jac, _, _, hess = period_maps(constants, rest, zeros, zeros, weights.vibration_only())
    jac, hess = np.asarray(jac[0], np.float64), np.asarray(hess[0], np.float64)  # (3, ...)
    hess = 0.5 * (hess + np.swapaxes(hess, -1, -2))
    s, idx = 2 * r_sim, _mode_index(r_sim, r)
    a = jac[:, idx][:, :, idx]
    b = jac[:, idx, s:]
    q = 0.5 * hess[:, idx][:, :, idx]
    n = 0.5 * hess[:, idx, s:]
    r_vib = 0.5 * hess[:, s:, s:]
    gain = np.asarray(constants.sensor_constant)[:, None] * np.asarray(constants.sensor_gain)
    c_q = gain[:, :, None] * np.asarray(constants.sensor_matrix)[:, :, :r]
    c = np.concatenate([c_q, np.zeros_like(c_q)], axis=-1)
    return LQGModel(a=a, b=b, c=c, gamma=_force_input(constants, r), q=q, n=n, r_vib=r_vib,
                    modes=r)  # fmt: skip


def _transition(constants: ModelConstants) -> tuple[np.ndarray, np.ndarray]:
    """The exact plant step Φ (3, r, 2, 2) and its hold column (3, r, 2) (`flexjax.plant`)."""
    omega, zeta = np.asarray(constants.omega, np.float64), np.asarray(constants.zeta, np.float64)
    a11, a12, a21, a22 = (np.asarray(x) for x in oscillator_transition(omega, zeta, constants.dt))
    phi = np.stack([np.stack([a11, a12], -1), np.stack([a21, a22], -1)], -2)
    hold = np.stack([(1 - a11) / omega**2, a12], -1)
    return phi, hold


def _force_input(constants: ModelConstants, r: int) -> np.ndarray:
    """Γ (3, 2r, r): x_{n+1} gains Γ u for a force u per unit modal mass held over the
    period, Σ_{i<k} Φ^i h (h the hold column of one plant step)."""
    phi, hold = _transition(constants)
    total, power = np.zeros_like(hold), np.broadcast_to(np.eye(2), phi.shape).copy()
    for _ in range(constants.substeps):
        total += np.einsum("lrij,lrj->lri", power, hold)
        power = phi @ power
    gamma = np.zeros((N_LINKS, 2 * r, r))
    j = np.arange(r)
    gamma[:, j, j] = total[:, :r, 0]
    gamma[:, r + j, j] = total[:, :r, 1]
    return gamma


def period_forcing(constants: ModelConstants, drive: Drive, modes: int | None = None) -> Array:
    """w_n (N_c, 3, 2r): the state at t_{n+1}, from rest at t_n, under the drive's rigid
    increments of period n alone (no β̇² term), Σ_{i<k} Φ^{k−1−i} (dq, dv)_{nk+i}."""
    r_sim, k = constants.r_sim, constants.substeps
    r = r_sim if modes is None else modes
    phi = jnp.asarray(_transition(constants)[0][:, :r], constants.omega.dtype)  # (3, r, 2, 2)
    n_samples = drive.dq.shape[0] // k
    inc = jnp.stack([drive.dq[..., :r], drive.dv[..., :r]], -1)  # (N, 3, r, 2)
    inc = inc.reshape(n_samples, k, N_LINKS, r, 2)
    x = jnp.zeros((n_samples, N_LINKS, r, 2), inc.dtype)
    for i in range(k):  # k is small (plant steps per period): unrolled
        x = jnp.einsum("lrij,nlrj->nlri", phi, x) + inc[:, i]
    return jnp.concatenate([x[..., 0], x[..., 1]], axis=-1)


def solve_dare(
    a: np.ndarray,
    b: np.ndarray,
    q: np.ndarray,
    r: np.ndarray,
    s: np.ndarray | None = None,
    tol: float = 1e-14,
    max_iter: int = 100,
    refine: int = 2,
) -> np.ndarray:
    """The stabilising solution X of X = Aᵀ X A + Q − (Aᵀ X B + S)(R + Bᵀ X B)⁻¹(Bᵀ X A + Sᵀ)
    (SciPy's `solve_discrete_are(a, b, q, r, s=s)` convention), A (n, n), B (n, m),
    Q (n, n) ≥ 0, R (m, m) > 0, S (n, m) with Q − S R⁻¹ Sᵀ ≥ 0.

    Structured doubling (Chu, Fan, Lin 2005) on A' = A − B R⁻¹ Sᵀ, G = B R⁻¹ Bᵀ,
    H = Q − S R⁻¹ Sᵀ: A_{k+1} = A_k (I + G_k H_k)⁻¹ A_k, G_{k+1} = G_k +
    A_k (I + G_k H_k)⁻¹ G_k A_kᵀ, H_{k+1} = H_k + A_kᵀ H_k (I + G_k H_k)⁻¹ A_k → X,
    quadratically convergent; stops when ‖ΔH‖ ≤ tol ‖H‖ (Frobenius). Then `refine`
    Newton (Kleinman–Hewer) steps, each an exact Stein solve (O(n⁶): small n only)."""
    a, b, q, r = (np.asarray(x, np.float64) for x in (a, b, q, r))
    s = np.zeros_like(b) if s is None else np.asarray(s, np.float64)
    r_inv_st = np.linalg.solve(r, s.T)
    ak = a - b @ np.linalg.solve(r, s.T)
    gk = b @ np.linalg.solve(r, b.T)
    hk = q - s @ r_inv_st
    gk, hk = 0.5 * (gk + gk.T), 0.5 * (hk + hk.T)
    eye = np.eye(a.shape[0])
    for _ in range(max_iter):
        w = eye + gk @ hk
        w_a = np.linalg.solve(w, ak)  # (I + G H)⁻¹ A
        w_g = np.linalg.solve(w, gk)  # (I + G H)⁻¹ G
        h_next = hk + ak.T @ hk @ w_a
        gk = gk + ak @ w_g @ ak.T
        ak = ak @ w_a
        gk, h_next = 0.5 * (gk + gk.T), 0.5 * (h_next + h_next.T)
        done = np.linalg.norm(h_next - hk) <= tol * np.linalg.norm(h_next)
        hk = h_next
        if done:
            break
    else:
        raise RuntimeError(f"solve_dare: no convergence in {max_iter} doubling steps")
    # Doubling loses digits when the state is badly scaled (here q ~ 1e−6 against
    # q̇ ~ 1e−3, sensor gains ~ 1e4): polish by Newton's method (Hewer 1971), whose
    # Stein equation X = A_cᵀ X A_c + H + Kᵀ R K is solved exactly via Kronecker products
    # (2r ≤ 10 here: a 100 × 100 system).
    a_mod = a - b @ r_inv_st
    for _ in range(refine):
        k = np.linalg.solve(r + b.T @ hk @ b, b.T @ hk @ a_mod)
        a_cl = a_mod - b @ k
        rhs = q - s @ r_inv_st + k.T @ r @ k
        lhs = np.eye(a.shape[0] ** 2) - np.kron(a_cl.T, a_cl.T)
        hk = np.linalg.solve(lhs, rhs.reshape(-1)).reshape(a.shape)
        hk = 0.5 * (hk + hk.T)
    return hk


def lq_gain(model: LQGModel, effort: float) -> tuple[np.ndarray, np.ndarray]:
    """(K (3, m, 2r), S (3, 2r, 2r)) of the stationary LQ problem with R = R_vib + e I,
    `effort` e > 0 in 1/V² per period and patch (module docstring, "Cost")."""
    if not (np.isfinite(effort) and effort > 0):
        raise ValueError(f"effort must be finite and > 0, got {effort!r}")
    m = model.b.shape[-1]
    gains, values = [], []
    for link in range(N_LINKS):
        a, b, n = model.a[link], model.b[link], model.n[link]
        r = model.r_vib[link] + effort * np.eye(m)
        s = solve_dare(a, b, model.q[link], r, n)
        gains.append(np.linalg.solve(r + b.T @ s @ b, b.T @ s @ a + n.T))
        values.append(s)
    return np.stack(gains), np.stack(values)


def kalman_gain(
    model: LQGModel,
    sensor_noise: float = DEFAULT_SENSOR_NOISE,
    force_noise: float = DEFAULT_FORCE_NOISE,
) -> tuple[np.ndarray, np.ndarray]:
    """(L (3, 2r, m), P (3, 2r, 2r)): the stationary Kalman gain and prior covariance for
    W = σ_f² Γ Γᵀ and sensor noise σ² I (module docstring, "Kalman filter")."""
    if not (sensor_noise > 0 and force_noise > 0):
        raise ValueError(f"noise levels must be > 0, got σ={sensor_noise!r}, σ_f={force_noise!r}")
    m = model.c.shape[-2]
    gains, covs = [], []
    for link in range(N_LINKS):
        a, c, g = model.a[link], model.c[link], model.gamma[link]
        w = force_noise**2 * g @ g.T
        v = sensor_noise**2 * np.eye(m)
        p = solve_dare(a.T, c.T, w, v)
        gains.append(p @ c.T @ np.linalg.inv(c @ p @ c.T + v))
        covs.append(p)
    return np.stack(gains), np.stack(covs)


@pytree_dataclass
class LQGState:
    """The controller's state: the sample index and A x̂_{n−1|n−1} + B V_{n−1} (the
    prediction of sample n before its forcing w_{n−1} is added; 0 at sample 0)."""

    index: Array  # () int32
    estimate: Array  # (3, 2r)


@pytree_dataclass
class LQG:
    """Parameters of `lqg` (arrays in the plant's dtype); P = `preview` is static."""

    a: Array  # (3, 2r, 2r)
    b: Array  # (3, 2r, m)
    c: Array  # (3, m, 2r)
    k: Array  # (3, m, 2r) LQ gain
    kalman: Array  # (3, 2r, m) Kalman gain L
    m_ff: Array  # (P + 1, 3, m, 2r) M_k = G⁻¹ Bᵀ (A_clᵀ)^k S
    w: Array  # (N_c + 1, 3, 2r) w_n, the plan's period forcing; a zero row appended
    w_held: Array  # (N_c + 1, 3, 2r) w̃_n = Γ f(t_n), the sample's forcing held
    v_saturation: Array  # () the amplifier limit the prediction clips at, V
    preview: int = static_field(default=0)

    def init_state(self) -> LQGState:
        """Sample 0, x̂_{0|−1} = 0 (the plant starts at rest in every library scenario)."""
        return LQGState(
            index=jnp.zeros((), jnp.int32), estimate=jnp.zeros(self.a.shape[:2], self.a.dtype)
        )


def held_forcing(
    constants: ModelConstants, motion: SampledMotion, modes: int | None = None
) -> Array:
    """w̃_n (N_c + 1, 3, 2r): Γ f(t_n), the rigid forcing per unit modal mass at each
    control sample (`flexjax.drive.rigid_force` of the commanded samples) held over one
    period, on the first `modes` modes (default r_sim)."""
    r = constants.r_sim if modes is None else modes
    s = motion.samples
    slider = s.rho_dd * jnp.sin(constants.guide_angle - s.beta)
    force = rigid_force(constants, slider, s.beta_dd)[..., :r]  # (N_c + 1, 3, r)
    gamma = jnp.asarray(_force_input(constants, r), force.dtype)  # (3, 2r, r)
    return jnp.einsum("lsr,nlr->nls", gamma, force)


def plan_forcing(
    constants: ModelConstants, motion: SampledMotion | None, modes: int | None = None
) -> tuple[Array, Array]:
    """(w (N_c + 1, 3, 2r), w̃ (N_c + 1, 3, 2r)): the plan's period forcing with a zero
    row appended (after the end) and its held sample forcing, as `LQG.w` / `LQG.w_held`
    (one zero row each when `motion` is None: no feedforward)."""
    r = constants.r_sim if modes is None else modes
    dtype = constants.omega.dtype
    if motion is None:
        zero = jnp.zeros((1, N_LINKS, 2 * r), dtype)
        return zero, zero
    w = period_forcing(constants, rigid_drive(motion, constants), r)
    w = jnp.concatenate([w, jnp.zeros_like(w[:1])])
    return w, held_forcing(constants, motion, r).astype(dtype)


def lqg_params(
    constants: ModelConstants,
    motion: SampledMotion | None,
    effort: float,
    preview: int = 0,
    modes: int | None = None,
    sensor_noise: float = DEFAULT_SENSOR_NOISE,
    force_noise: float = DEFAULT_FORCE_NOISE,
    weights: ObjectiveWeights = DEFAULT_WEIGHTS,
    model: LQGModel | None = None,
) -> LQG:
    """The LQG controller of the plant model `constants` (module docstring).

    Args:
        motion: the run's plan (`flexjax.drive.sample_motion` on the grid of
            `constants`); its forcing w_n comes from `rigid_drive`, w̃_n from its samples.
            None: no feedforward (w = 0), feedback only.
        effort: e > 0, 1/V² per period and patch (R = R_vib + e I).
        preview: P ≥ 0, the declared preview: the samples n … n+P are read (static).
        modes: r, the modelled modes (default r_sim).
        sensor_noise, force_noise: σ (V) and σ_f of the Kalman design.
        weights: the objective whose vibration part is the state cost.
        model: `lqg_model(constants, modes, weights)` when it is at hand (it costs a
            compilation of the kernel's period map).

    Returns `LQG`; start a rollout with `params.init_state()`.
    """
    if not isinstance(preview, int) or preview < 0:
        raise ValueError(f"preview must be an int ≥ 0, got {preview!r}")
    model = lqg_model(constants, modes, weights) if model is None else model
    m_ff, k, l = lqg_gains(model, effort, preview, sensor_noise, force_noise)  # noqa: E741
    w, w_held = plan_forcing(constants, motion, model.modes)
    dtype = constants.omega.dtype

    def arr(x):
        return jnp.asarray(x, dtype)

    return LQG(a=arr(model.a), b=arr(model.b), c=arr(model.c), k=arr(k), kalman=arr(l),
               m_ff=arr(m_ff), w=w, w_held=w_held, v_saturation=arr(constants.v_saturation),
               preview=preview)  # fmt: skip


def lqg_gains(
    model: LQGModel,
    effort: float,
    preview: int = 0,
    sensor_noise: float = DEFAULT_SENSOR_NOISE,
    force_noise: float = DEFAULT_FORCE_NOISE,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(M (P + 1, 3, m, 2r), K (3, m, 2r), L (3, 2r, m)): the preview, LQ and Kalman
    gains of `model` at `effort` (module docstring), NumPy float64."""
    k, s = lq_gain(model, effort)
    l, _ = kalman_gain(model, sensor_noise, force_noise)  # noqa: E741
    a, b = model.a, model.b
    g = model.r_vib + effort * np.eye(b.shape[-1]) + np.swapaxes(b, 1, 2) @ s @ b
    a_cl_t = np.swapaxes(a - b @ k, 1, 2)
    term = np.linalg.solve(g, np.swapaxes(b, 1, 2))  # G⁻¹ Bᵀ (3, m, 2r)
    power = s.copy()  # (A_clᵀ)^k S
    m_ff = []
    for _ in range(preview + 1):
        m_ff.append(term @ power)
        power = a_cl_t @ power
    return np.stack(m_ff), k, l


def lqg(params: LQG, state: LQGState, measurement: Measurement) -> tuple[Array, LQGState]:
    """One sample n of LQG with preview (module docstring): add w_{n−1} to the
    prediction, update x̂ with the measured V_s (3, m), V_n = −K x̂ + u_ff,n (3, m)
    with u_ff,n from w_n … w_{n+P−1} and w̃_{n+P}, then A x̂ + B clip(V_n) for n + 1."""
    n, x = state.index, state.estimate
    last = params.w.shape[0] - 1
    x = x + jnp.where(n > 0, params.w[jnp.clip(n - 1, 0, last)], 0.0)
    y = measurement.v_sensor.astype(x.dtype)
    x = x + jnp.einsum("lsm,lm->ls", params.kalman, y - jnp.einsum("lms,ls->lm", params.c, x))
    p = params.preview
    rows = jnp.minimum(n + jnp.arange(p), last)
    exact = jnp.einsum("plms,pls->lm", params.m_ff[:p], params.w[rows])
    held_row = jnp.minimum(n + p, params.w_held.shape[0] - 1)
    held = jnp.where(n + p <= params.w_held.shape[0] - 1, params.w_held[held_row], 0.0)
    u_ff = -exact - jnp.einsum("lms,ls->lm", params.m_ff[p], held)
    volts = u_ff - jnp.einsum("lms,ls->lm", params.k, x)
    applied = jnp.clip(volts, -params.v_saturation, params.v_saturation)
    x_next = jnp.einsum("lst,lt->ls", params.a, x) + jnp.einsum("lsm,lm->ls", params.b, applied)
    return volts.astype(measurement.v_sensor.dtype), LQGState(index=n + 1, estimate=x_next)

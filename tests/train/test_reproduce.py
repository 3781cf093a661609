"""`python -m train.reproduce --quick`: its files, its table, and its numbers checked
against an independent recomputation and against the paper's printed values."""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest

pytest.importorskip("matplotlib")

import flexjax as fj  # noqa: E402
from flexjax.control import no_control  # noqa: E402
from flexjax.rollout import rollout  # noqa: E402

FIGURES = (
    "fig05_deflection_three_links.png",
    "fig06_modes_link1.png",
    "fig08_sensor_quarter_link1.png",
    "fig09_sensor_mid_link1.png",
    "fig10_sensor_three_quarter_link1.png",
    "fig11_spectrum_mode1_link1.png",
    "fig12_spectrum_mode2_link1.png",
)

# The paper's printed numbers (its §3.4 eq. (22) and §4; f and ζ as MODEL.md §3 quotes
# the paper's modal test), typed here independently of the library's constants.
PAPER_PRINTED = {
    "model.f1_hz": 92.5,
    "model.f2_hz": 241.3,
    "model.zeta1": 0.041,
    "model.zeta2": 0.013,
    "sim.emc_ratio.link1.mode2": 0.315,
    "sim.emc_ratio.link1.mode3": 0.041,
    "sim.emc_ratio.link2.mode2": 0.384,
    "sim.emc_ratio.link2.mode3": 0.036,
    "sim.emc_ratio.link3.mode2": 0.291,
    "sim.emc_ratio.link3.mode3": 0.044,
    "exp.g_q": 118.7,
    "exp.g_v": 24.3,
    "exp.mode2_ratio": 0.259,
    "exp.reduction_mode1_pct.link1": 57.78,
    "exp.reduction_mode2_pct.link1": 44.96,
    "exp.settling_s.link1.controlled": 0.08,
}

QUICK_RAMPS_MS = ("1", "10")
RATIO_KEYS = [f"link{i}.mode{j}" for i in (1, 2, 3) for j in (2, 3)]

EXPECTED_KEYS = (
    *PAPER_PRINTED,
    "sim.weighting",
    "sim.g_q.mode1",
    "sim.g_v.mode1",
    "sim.closed_loop_zeta1.link1",
    "sim.rms_motion_mm.uncontrolled",
    "sim.rms_motion_mm.EMC",
    "sim.rms_residual_mm.uncontrolled",
    "sim.rms_residual_mm.EMC",
    "sim.settling_s.EMC",
    "sim.v_peak.EMC",
    "sim.v_rms.EMC",
    "exp.closed_loop_zeta1.link1",
    "exp.closed_loop_zeta2.link1",
    "exp.v_peak.link1.controlled",
    "exp.v_rms.link1.controlled",
    *(f"sweep.t_ramp_{ms}ms.emc_ratio.{k}" for ms in QUICK_RAMPS_MS for k in RATIO_KEYS),
)


@pytest.fixture(scope="module")
def output(quick_reproduction):
    """The session's one `python -m train.reproduce --quick` (tests/conftest.py)."""
    out, payload = quick_reproduction
    rows = {r["key"]: r for r in payload["rows"]}
    return out, payload, rows


def test_figures_and_table_files_exist(output):
    out, payload, rows = output
    for name in FIGURES:
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", name
        assert len(data) > 10_000, name
    table = (out / "table.md").read_text()
    assert "| key | quantity | paper | ours | why |" in table
    for key in rows:
        assert f"`{key}`" in table
    assert sorted(payload["figures"]) == sorted(str(out / n) for n in FIGURES)


def test_json_has_the_expected_keys_with_finite_numbers(output):
    _, payload, rows = output
    assert payload["config"]["quick"] is True
    assert payload["config"]["n_rev"] == 1
    assert math.isfinite(payload["runtime_s"])
    missing = [k for k in EXPECTED_KEYS if k not in rows]
    assert not missing, missing
    for key, row in rows.items():
        assert set(row) >= {"section", "key", "quantity", "paper", "ours", "why"}, key
        assert isinstance(row["ours"], float) and math.isfinite(row["ours"]), key
        assert row["paper"] is None or math.isfinite(row["paper"]), key
        assert row["why"], key


def test_paper_numbers_are_the_printed_values(output):
    _, _, rows = output
    for key, value in PAPER_PRINTED.items():
        assert rows[key]["paper"] == value, key
    assert rows["exp.settling_s.link1.controlled"]["paper_is_bound"] is True
    for ms in QUICK_RAMPS_MS:
        for k in RATIO_KEYS:
            assert (
                rows[f"sweep.t_ramp_{ms}ms.emc_ratio.{k}"]["paper"]
                == PAPER_PRINTED[f"sim.emc_ratio.{k}"]
            )
    # The experiment's gains are the paper's, applied as given.
    for key in ("exp.g_q", "exp.g_v", "exp.mode2_ratio"):
        assert rows[key]["ours"] == pytest.approx(rows[key]["paper"], rel=1e-12)


def _uncontrolled_circle(config):
    """(params, constants, trajectory, sampled motion, recorded samples) of an uncontrolled
    flexjax rollout of the reproduction's paper circle (its n_rev, ramp and rest)."""
    params = fj.PlantParams()
    constants = fj.model_constants(params)
    trajectory = fj.PaperCircle(
        n_rev=config["n_rev"], t_ramp=config["t_ramp_s"], rest=config["rest_s"]
    )
    scenario = fj.sample_motion(trajectory, params.geometry, params.dt, params.substeps)
    drive = fj.rigid_drive(scenario, constants)
    run = jax.jit(rollout, static_argnames=("controller", "record", "unroll"))
    return params, constants, trajectory, scenario, run(constants, drive, no_control).recorded


def test_emc_ratios_equal_an_independent_recomputation(output):
    """c_ij = (E_ij / E_i1)(ω_i1 / ω_ij), E = mean(ω² q̂² + q̂̇²), q̂ = W_s λ_s A_s q from
    the recorded q of an uncontrolled rollout, W_s = pinv(A_s[:, :3]) / λ_s (NumPy)."""
    _, payload, rows = output
    config = payload["config"]
    params, constants, trajectory, scenario, recorded = _uncontrolled_circle(config)
    q, q_dot = np.asarray(recorded.q), np.asarray(recorded.q_dot)  # (N, 3, r)
    a_s = np.asarray(constants.sensor_matrix)  # (3, m, r)
    lam_s = np.asarray(constants.sensor_constant)  # (3,)
    omega = np.asarray(constants.omega)[:, :3]
    energies = np.zeros((3, 3))
    for i in range(3):
        w_s = np.linalg.pinv(a_s[i, :, :3]) / lam_s[i]  # (3, m)
        to_hat = w_s @ (lam_s[i] * a_s[i])  # (3, r)
        q_hat, q_hat_dot = q[:, i] @ to_hat.T, q_dot[:, i] @ to_hat.T
        energies[i] = np.mean(omega[i] ** 2 * q_hat**2 + q_hat_dot**2, axis=0)
    ratios = energies / energies[:, :1] * (omega[:, :1] / omega)
    assert config["t_ramp_s"] == 1e-3
    for i in (1, 2, 3):
        for j in (2, 3):
            for key in (
                f"sim.emc_ratio.link{i}.mode{j}",
                f"sweep.t_ramp_1ms.emc_ratio.link{i}.mode{j}",
            ):
                assert rows[key]["ours"] == pytest.approx(ratios[i - 1, j - 1], rel=1e-7), key


def test_deflection_rows_read_the_three_quarter_point(output):
    """The reproduction keeps the paper's probe: its RMS rows are w(3L/4) = Σ Y_j(3L/4) q_j
    (Y_j of eq. (2) written out) of an independent uncontrolled rollout, not the tip
    w(L) that MODEL.md §7's metrics read."""
    from tests.flexjax._reference import mode_shape, pinned_free_roots

    _, payload, rows = output
    config = payload["config"]
    params, constants, trajectory, scenario, recorded = _uncontrolled_circle(config)
    q = np.asarray(recorded.q)  # (N, 3, r)
    link = params.link
    theta = pinned_free_roots(q.shape[-1])
    probe, tip = mode_shape(theta, [0.75 * link.length, link.length], link.mass, link.length)
    t = np.asarray(scenario.t_samples)[:-1]
    motion = t < trajectory.motion_time

    def rms_mm(shapes, phase):
        return 1e3 * np.sqrt(np.mean((q[phase] @ shapes) ** 2, axis=0)).mean()

    got = rows["sim.rms_motion_mm.uncontrolled"]["ours"]
    assert got == pytest.approx(rms_mm(probe, motion), rel=1e-9)
    assert rows["sim.rms_residual_mm.uncontrolled"]["ours"] == pytest.approx(
        rms_mm(probe, ~motion), rel=1e-9
    )
    assert rms_mm(tip, motion) > 1.5 * got  # the tip would read a different number

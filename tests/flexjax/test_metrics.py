"""Metrics (MODEL.md §7) against hand-computed values on synthetic signals.

One mode per link with Y = C at the point read (the `shapes` argument), so q = w / C
gives any wanted deflection w there. Grid: N = 1000 samples, dt = 1 ms (t = 0 … 0.999 s),
stop at 0.4 s: the motion phase is 400 samples, the residual 600, both whole periods of
10, 50 and 120 Hz. The tip metrics of the real plant are checked against
w(L) = Σ Y_j(L) q_j with Y_j of eq. (2) written out independently (tests/flexjax/_reference).
"""

import json
import math

import numpy as np
import pytest

from flexjax.metrics import (
    DIVERGENCE_DEFLECTION_M,
    DIVERGENCE_REASONS,
    LOSS_KEYS,
    METRIC_KEYS,
    NO_CONTROL_KEYS,
    TABLE_KEYS,
    PeriodCosts,
    Reference,
    amplitude_spectrum,
    batch_metrics,
    bootstrap_interval,
    bound_fraction,
    divergence,
    find_divergence,
    find_limit_cycle,
    loss_metrics,
    metric_keys,
    peak_amplitude,
    pooled_v_rms,
    probe_deflection,
    quasi_static_share,
    reference_from_trace,
    reference_from_uncontrolled,
    rollout_metrics,
    summarize,
    trace_metrics,
)
from tests.flexjax._reference import mode_shape, pinned_free_roots

DT = 1e-3
N = 1000
T = np.arange(N) * DT
T_STOP = 0.4
MOTION = T < T_STOP
C = 0.5
PROBE = np.full((3, 1), C)
OMEGA = np.full((3, 1), 2 * np.pi * 10.0)
F1, F2 = 50.0, 120.0
REF = Reference(residual_peak_m=np.full(3, 1e-4), frequencies_hz=(F1, F2))


def tone(f, phase=0.0):
    return np.sin(2 * np.pi * f * T + phase)


def run(w=None, v_act=None, q_hat=None):
    """Arrays of a run whose deflection at 3L/4 is `w` (N, 3)."""
    w = np.zeros((N, 3)) if w is None else w
    q = (w / C)[..., None]
    return dict(
        t=T,
        q=q,
        q_dot=np.gradient(q, DT, axis=0),
        v_act=np.zeros((N, 3, 3)) if v_act is None else v_act,
        w_patch=np.repeat(w[..., None], 3, axis=2),
        q_hat=q_hat,
    )


def metrics(arrays, reference=REF, controlled=(0, 1, 2), omega=OMEGA, **kwargs):
    return rollout_metrics(
        arrays["t"],
        arrays["q"],
        arrays["q_dot"],
        arrays["v_act"],
        arrays["w_patch"],
        arrays["q_hat"],
        omega=omega,
        shapes=PROBE,
        motion_end_s=T_STOP,
        reference=reference,
        controlled_links=controlled,
        **kwargs,
    )


def test_probe_deflection():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(4, 7, 3, 2))
    shapes = rng.normal(size=(3, 2))
    w = probe_deflection(q, shapes)
    assert w.shape == (4, 7, 3)
    np.testing.assert_allclose(w, q[..., 0] * shapes[:, 0] + q[..., 1] * shapes[:, 1])


def test_pure_tone_peaks_at_its_amplitude():
    x = np.stack([3.0 + 0.7 * tone(F1, 0.3), -1.0 + 2.5 * tone(F2, 1.1)], axis=1)
    f, amp = amplitude_spectrum(x, DT)
    assert amp.shape == (N // 2 + 1, 2)
    np.testing.assert_allclose(f[1] - f[0], 1.0)
    np.testing.assert_allclose(amp.max(axis=0), [0.7, 2.5], rtol=1e-12)
    np.testing.assert_allclose(f[amp.argmax(axis=0)], [F1, F2])
    assert amp[0].max() < 1e-12  # the mean is removed
    f_last, amp_last = amplitude_spectrum(x.T, DT, axis=-1)
    np.testing.assert_array_equal(f_last, f)
    np.testing.assert_allclose(amp_last, amp.T)


def test_zero_padding_recovers_an_off_bin_tone():
    x = 0.7 * tone(F1 + 0.5)  # half a bin off: Hann scalloping loss of 15 %
    _, amp = amplitude_spectrum(x, DT)
    assert 0.8 * 0.7 < amp.max() < 0.86 * 0.7
    _, amp_padded = amplitude_spectrum(x, DT, n_fft=16 * N)
    np.testing.assert_allclose(amp_padded.max(), 0.7, rtol=0.01)


def test_peak_amplitude_searches_plus_minus_ten_percent():
    f, amp = amplitude_spectrum(1.0 * tone(50.0) + 2.0 * tone(80.0), DT)
    assert peak_amplitude(f, amp, 50.0) == pytest.approx(1.0, rel=1e-12)  # 45 … 55 Hz
    assert peak_amplitude(f, amp, 75.0) == pytest.approx(2.0, rel=1e-12)  # 67.5 … 82.5 Hz
    assert peak_amplitude(f, amp, 100.0) < 1e-12  # 90 … 110 Hz
    assert peak_amplitude(f, amp, 80.0, band=0.01) == pytest.approx(2.0, rel=1e-12)
    _, amps = amplitude_spectrum(np.stack([tone(50.0), 2 * tone(80.0)], axis=1), DT)
    np.testing.assert_allclose(peak_amplitude(f, amps, [50.0, 80.0]), [1.0, 2.0], rtol=1e-12)
    with pytest.raises(ValueError, match="no frequency bin"):
        peak_amplitude(f, amp, 0.5)


def test_rms_and_peak_over_whole_periods():
    a = np.array([1e-4, 2e-4, 3e-4])
    b = np.array([1e-5, 2e-5, 4e-5])
    w = np.where(MOTION[:, None], a * tone(10.0)[:, None], b * tone(50.0)[:, None])
    m = metrics(run(w))
    assert m["diverged"] is False and m["diverged_at_s"] is None
    for i in range(3):
        assert m[f"rms_motion_mm.link{i + 1}"] == pytest.approx(1e3 * a[i] / math.sqrt(2))
        assert m[f"rms_residual_mm.link{i + 1}"] == pytest.approx(1e3 * b[i] / math.sqrt(2))
        assert m[f"peak_residual_mm.link{i + 1}"] == pytest.approx(1e3 * b[i])
    assert m["rms_motion_mm"] == pytest.approx(1e3 * a.mean() / math.sqrt(2))
    assert m["rms_residual_mm"] == pytest.approx(1e3 * b.mean() / math.sqrt(2))
    assert m["peak_residual_mm"] == pytest.approx(1e3 * b.max())
    assert set(metric_keys()) <= m.keys() and set(METRIC_KEYS) <= m.keys()


def test_settling_of_a_decaying_sinusoid():
    sigma = np.array([20.0, 40.0, 10.0])  # 1/s
    peak = REF.residual_peak_m  # threshold 5 % of it
    tau = T - T_STOP
    w = np.where(
        MOTION[:, None],
        0.0,
        peak * np.exp(-sigma * tau[:, None]) * np.sin(2 * np.pi * F1 * tau)[:, None],
    )
    m = metrics(run(w))
    envelope_crossing = np.log(20.0) / sigma  # A e^{-στ} = 0.05 A
    for i in range(3):
        settling = m[f"settling_s.link{i + 1}"]
        assert envelope_crossing[i] - 1 / F1 <= settling <= envelope_crossing[i]
    assert m["settling_s"] == m["settling_s.link3"]


def test_settling_exact_zero_and_inf():
    threshold = 0.05 * REF.residual_peak_m[0]  # the same for the three links
    k = int(np.argmin(MOTION))  # first residual sample
    w = np.zeros((N, 3))
    w[MOTION] = 10 * threshold  # large during the motion: ignored
    w[k : k + 123, 0] = -2 * threshold  # last exceedance at sample k + 122
    w[k + 123 :, 0] = 0.9 * threshold  # below from there on
    w[k:, 1] = 1.0 * threshold  # equal is not above: never exceeds
    m = metrics(run(w))
    assert m["settling_s.link1"] == pytest.approx(T[k + 122] - T_STOP)
    assert m["settling_s.link2"] == 0.0
    assert m["settling_s.link3"] == 0.0
    assert m["settling_s"] == pytest.approx(0.122)
    w[-1, 2] = 1.01 * threshold  # still above at the end of the run
    m = metrics(run(w))
    assert m["settling_s.link3"] == math.inf and m["settling_s"] == math.inf


def modal_tones(a1, a2):
    """q̂ (N, 3, 2): mode 1 at F1 with amplitudes a1 (3,), mode 2 at F2 with a2 (3,)."""
    return np.stack(
        [np.asarray(a1) * tone(F1)[:, None], np.asarray(a2) * tone(F2, 0.4)[:, None]], axis=2
    )


def test_reference_from_uncontrolled():
    peak = np.array([1e-4, 2e-4, 3e-4])
    w = np.where(MOTION[:, None], 5e-4, peak * tone(F1)[:, None])
    arrays = run(w, q_hat=modal_tones([1e-3, 2e-3, 3e-3], [4e-4, 5e-4, 6e-4]))
    ref = reference_from_uncontrolled(
        T,
        arrays["q"],
        arrays["q_hat"],
        shapes=PROBE,
        motion_end_s=T_STOP,
        frequencies_hz=(F1, F2),
    )
    np.testing.assert_allclose(ref.residual_peak_m, peak)
    np.testing.assert_allclose(ref.frequencies_hz, [[F1, F2]] * 3)
    np.testing.assert_allclose(
        ref.mode_peaks, [[1e-3, 4e-4], [2e-3, 5e-4], [3e-3, 6e-4]], rtol=1e-12
    )
    from_trace = reference_from_trace(
        arrays, shapes=PROBE, motion_end_s=T_STOP, frequencies_hz=[[F1, F2]] * 3
    )
    np.testing.assert_array_equal(from_trace.mode_peaks, ref.mode_peaks)
    no_q_hat = reference_from_uncontrolled(
        T, arrays["q"], None, shapes=PROBE, motion_end_s=T_STOP, frequencies_hz=(F1, F2)
    )
    assert no_q_hat.mode_peaks is None
    with pytest.raises(ValueError, match="residual_peak_m"):
        reference_from_uncontrolled(
            T,
            0 * arrays["q"],
            None,
            shapes=PROBE,
            motion_end_s=T_STOP,
            frequencies_hz=(F1, F2),
        )


def test_reductions_of_halved_tones():
    a1, a2 = np.array([1e-3, 2e-3, 3e-3]), np.array([4e-4, 5e-4, 6e-4])
    unc = run(q_hat=modal_tones(a1, a2))
    w_unc = np.where(MOTION[:, None], 0.0, 1e-4 * tone(F1)[:, None])
    ref = reference_from_uncontrolled(
        T,
        run(w_unc)["q"],
        unc["q_hat"],
        shapes=PROBE,
        motion_end_s=T_STOP,
        frequencies_hz=(F1, F2),
    )
    factor1, factor2 = np.array([0.5, 0.8, 0.5]), np.array([0.25, 0.25, 1.0])
    ctrl = run(q_hat=modal_tones(factor1 * a1, factor2 * a2))
    m = metrics(ctrl, ref)
    np.testing.assert_allclose(
        [m[f"reduction_mode1_pct.link{i}"] for i in (1, 2, 3)], [50.0, 20.0, 50.0], atol=1e-9
    )
    np.testing.assert_allclose(
        [m[f"reduction_mode2_pct.link{i}"] for i in (1, 2, 3)], [75.0, 75.0, 0.0], atol=1e-9
    )
    assert m["reduction_mode1_pct"] == pytest.approx(40.0)
    assert m["reduction_mode2_pct"] == pytest.approx(50.0)
    paper = metrics(ctrl, ref, controlled=(0,))  # the experiment: link 1 only
    assert paper["reduction_mode1_pct"] == pytest.approx(50.0)
    assert paper["reduction_mode2_pct"] == pytest.approx(75.0)
    assert "reduction_mode1_pct.link2" not in paper and "rms_motion_mm.link2" in paper
    one_mode = metrics(run(q_hat=ctrl["q_hat"][..., :1]), ref)
    assert one_mode["reduction_mode1_pct"] == pytest.approx(40.0)
    assert one_mode["reduction_mode2_pct"] is None and one_mode["reduction_mode2_pct.link1"] is None
    no_q_hat = metrics(run(), ref)
    assert no_q_hat["reduction_mode1_pct"] is None and no_q_hat["reduction_mode1_pct.link3"] is None
    assert no_q_hat["control_energy"] == 0.0
    assert metrics(ctrl, REF)["reduction_mode1_pct"] is None  # reference without q̂


def test_frequencies_must_match_the_reference():
    arrays = run(q_hat=modal_tones([1, 1, 1], [1, 1, 1]))
    kwargs = dict(omega=OMEGA, shapes=PROBE, motion_end_s=T_STOP, reference=REF)
    args = [arrays[k] for k in ("t", "q", "q_dot", "v_act", "w_patch", "q_hat")]
    rollout_metrics(*args, frequencies_hz=(F1, F2), **kwargs)
    with pytest.raises(ValueError, match="differ from the reference"):
        rollout_metrics(*args, frequencies_hz=(F1, 2 * F2), **kwargs)


def test_control_energy_of_a_constant_voltage():
    v = -10.0
    m = metrics(run(v_act=np.full((N, 3, 3), v)))
    duration = T[-1] - T[0]
    assert m["control_energy"] == pytest.approx(9 * v**2 * duration)
    assert m["control_energy.link2"] == pytest.approx(3 * v**2 * duration)
    assert m["v_peak"] == pytest.approx(abs(v)) and m["v_rms"] == pytest.approx(abs(v))


def test_voltage_metrics_with_zero_order_hold():
    rng = np.random.default_rng(1)
    v_act = rng.uniform(-150, 150, size=(N, 3, 3))
    v_act[-1] = v_act[-2]  # the trace's last row repeats
    m = metrics(run(v_act=v_act))
    energy = sum((T[n + 1] - T[n]) * (v_act[n] ** 2).sum(axis=1) for n in range(N - 1))
    np.testing.assert_allclose([m[f"control_energy.link{i}"] for i in (1, 2, 3)], energy)
    assert m["control_energy"] == pytest.approx(energy.sum())
    duration = T[-1] - T[0]
    assert m["v_rms"] == pytest.approx(math.sqrt(energy.sum() / (9 * duration)))
    assert m["v_rms.link1"] == pytest.approx(math.sqrt(energy[0] / (3 * duration)))
    assert m["v_peak"] == pytest.approx(np.abs(v_act).max())
    assert m["v_peak.link3"] == pytest.approx(np.abs(v_act[:, 2]).max())
    # Constant per patch: v_peak is the largest, v_rms the RMS over the 9 patches.
    levels = np.array([[1.0, -2.0, 3.0], [0.0, 4.0, -5.0], [6.0, 0.5, -0.5]])
    m = metrics(run(v_act=np.broadcast_to(levels, (N, 3, 3)).copy()))
    assert m["v_peak"] == pytest.approx(6.0)
    assert m["v_rms"] == pytest.approx(math.sqrt((levels**2).mean()))
    assert m["v_rms.link2"] == pytest.approx(math.sqrt((levels[1] ** 2).mean()))
    assert m["v_peak.link1"] == pytest.approx(3.0)


def test_vib_energy_of_known_modal_motion():
    omega = np.array([[60.0, 400.0], [80.0, 500.0], [100.0, 600.0]])
    amp = np.array([[1e-4, 2e-5], [2e-4, 1e-5], [3e-4, 3e-5]])
    q = amp * np.sin(omega * T[:, None, None])
    q_dot = amp * omega * np.cos(omega * T[:, None, None])  # ω²q² + q̇² = ω²a², constant
    arrays = dict(run(), q=q, q_dot=q_dot)
    m = rollout_metrics(
        T, q, q_dot, arrays["v_act"], arrays["w_patch"], None,
        omega=omega, shapes=np.ones((3, 2)), motion_end_s=T_STOP, reference=REF,
    )  # fmt: skip
    duration = T[-1] - T[0]
    per_link = (omega**2 * amp**2).sum(axis=1) * duration
    np.testing.assert_allclose([m[f"vib_energy.link{i}"] for i in (1, 2, 3)], per_link, rtol=1e-12)
    assert m["vib_energy"] == pytest.approx(per_link.sum(), rel=1e-12)
    # Velocity only, q̇ = c t: ∫ c² t² dt = c² T³ / 3 (trapezoid error c² T dt² / 6).
    q_dot = np.broadcast_to((2.0 * T)[:, None, None], (N, 3, 2))
    m = rollout_metrics(
        T, 0 * q, q_dot, arrays["v_act"], arrays["w_patch"], None,
        omega=omega, shapes=np.ones((3, 2)), motion_end_s=T_STOP, reference=REF,
    )  # fmt: skip
    exact = 6 * 4.0 * duration**3 / 3
    assert m["vib_energy"] == pytest.approx(exact + 6 * 4.0 * duration * DT**2 / 6, rel=1e-9)


@pytest.mark.parametrize("where", ["q", "q_dot", "v_act", "q_hat", "w_patch", "6 mm"])
def test_divergence_is_flagged_with_its_time_and_no_numbers(where):
    arrays = run(1e-4 * np.tile(tone(F1)[:, None], 3), q_hat=modal_tones([1, 1, 1], [1, 1, 1]))
    k = 617
    if where == "6 mm":
        arrays["w_patch"][k:, 1, 2] = 6e-3  # above DIVERGENCE_DEFLECTION_M
    elif where == "v_act":
        arrays["v_act"][k, 2, 0] = np.inf
    else:
        arrays[where][k, 2, 0] = np.nan
    m = metrics(arrays, controlled=(0,))
    assert m["diverged"] is True
    assert m["diverged_at_s"] == pytest.approx(T[k])
    assert set(m) == {"diverged", "diverged_at_s", *metric_keys((0,))}
    assert all(m[key] is None for key in metric_keys((0,)))


def test_find_divergence_threshold():
    w = np.zeros((N, 3, 3))
    w[300:, 0, 1] = DIVERGENCE_DEFLECTION_M  # at the limit is not beyond it
    assert find_divergence(T, w) is None
    w[400, 0, 1] = -1.001 * DIVERGENCE_DEFLECTION_M
    assert find_divergence(T, w) == pytest.approx(T[400])


def test_no_nan_is_returned_silently():
    arrays = run()
    with pytest.raises(ValueError, match="no motion or no residual"):
        rollout_metrics(
            T, arrays["q"], arrays["q_dot"], arrays["v_act"], arrays["w_patch"], None,
            omega=OMEGA, shapes=PROBE, motion_end_s=2.0, reference=REF,
        )  # fmt: skip
    with pytest.raises(ValueError, match="uniform"):
        rollout_metrics(
            T**2, arrays["q"], arrays["q_dot"], arrays["v_act"], arrays["w_patch"], None,
            omega=OMEGA, shapes=PROBE, motion_end_s=T_STOP, reference=REF,
        )  # fmt: skip
    m = metrics(arrays)
    assert not any(isinstance(v, float) and math.isnan(v) for v in m.values())


def test_trace_metrics_equal_rollout_metrics():
    arrays = run(1e-4 * np.tile(tone(10.0)[:, None], 3), q_hat=modal_tones([1, 2, 3], [4, 5, 6]))
    trace = {k: v for k, v in arrays.items()}
    trace["meta"] = json.dumps({"diverged": False})
    ref = Reference(np.full(3, 1e-4), (F1, F2), np.ones((3, 2)))
    got = trace_metrics(trace, ref, T_STOP, None, (0, 1), PROBE, OMEGA)
    assert got == metrics(arrays, ref, controlled=(0, 1))
    del trace["q_hat"]
    assert (
        trace_metrics(trace, ref, T_STOP, (F1, F2), (0,), PROBE, OMEGA)["reduction_mode1_pct"]
        is None
    )


def test_batch_metrics_equal_a_loop():
    amps = [1e-4, 2e-4, 3e-4]
    runs = [
        run(
            a * np.tile(tone(10.0)[:, None], 3),
            np.full((N, 3, 3), a * 1e5),
            modal_tones([a] * 3, [a] * 3),
        )
        for a in amps
    ]
    runs[1]["q"][500, 0, 0] = np.nan  # one diverged run
    stack = {k: np.stack([r[k] for r in runs]) for k in runs[0]}
    refs = [Reference(np.full(3, 1e-4), (F1, F2), np.full((3, 2), a)) for a in (1e-4, 4e-4, 1e-3)]
    got = batch_metrics(
        stack["t"], stack["q"], stack["q_dot"], stack["v_act"], stack["w_patch"], stack["q_hat"],
        omega=np.stack([OMEGA] * 3), shapes=PROBE, motion_end_s=T_STOP, reference=refs,
    )  # fmt: skip
    assert got == [metrics(r, ref) for r, ref in zip(runs, refs, strict=True)]
    assert got[1]["diverged"] and not got[0]["diverged"]
    shared = batch_metrics(
        T, stack["q"], stack["q_dot"], stack["v_act"], stack["w_patch"], None,
        omega=OMEGA, shapes=PROBE, motion_end_s=[T_STOP] * 3, reference=REF,
    )  # fmt: skip
    assert shared[2] == metrics(dict(runs[2], q_hat=None))


def test_summarize_against_numpy():
    runs = [
        {"diverged": False, "diverged_at_s": None, "a": 1.0, "b": 2.0, "c": None, "s": 0.1},
        {"diverged": False, "diverged_at_s": None, "a": 3.0, "b": 5.0, "c": None, "s": 0.2},
        {"diverged": True, "diverged_at_s": 0.3, "a": None, "b": None, "c": None, "s": None},
        {"diverged": False, "diverged_at_s": None, "a": 8.0, "b": -1.0, "c": None, "s": math.inf},
    ]
    s = summarize(runs)
    assert s["n_runs"] == 4 and s["n_diverged"] == 1
    assert s["a"] == pytest.approx(np.mean([1, 3, 8])) and s["a.std"] == pytest.approx(
        np.std([1, 3, 8])
    )
    assert s["b"] == pytest.approx(np.mean([2, 5, -1])) and s["b.std"] == pytest.approx(
        np.std([2, 5, -1])
    )
    assert s["c"] is None and s["c.std"] is None
    assert s["s"] == math.inf and s["s.std"] == math.inf
    assert "diverged.std" not in s and "diverged_at_s" not in s
    # On real metric dicts: every key, mean over the runs that did not diverge.
    decay = 1e-4 * np.exp(-30.0 * (T - T_STOP)) * tone(F1)
    w = np.where(MOTION[:, None], [1e-4, 2e-4, 3e-4], decay[:, None])
    ms = [metrics(run(k * w, np.full((N, 3, 3), float(k)))) for k in (1, 2, 4)]
    s = summarize(ms + [dict.fromkeys(ms[0], None) | {"diverged": True}])
    assert s["n_diverged"] == 1
    for key in metric_keys():
        values = [m[key] for m in ms]
        if values[0] is None:
            assert s[key] is None
        else:
            assert s[key] == pytest.approx(np.mean(values))
            assert s[f"{key}.std"] == pytest.approx(np.std(values))
    assert s["control_energy"] == pytest.approx(
        np.mean([9 * k**2 * (T[-1] - T[0]) for k in (1, 2, 4)])
    )


# --------------------------------------------------------------------------------------
# Where deflection is read (MODEL.md §7): the tip, w(L)
# --------------------------------------------------------------------------------------


def test_tip_metrics_read_w_at_L_by_hand(constants, params):
    """With the plant's `tip_shapes`, the deflection metrics are those of w(L) =
    Σ_j Y_j(L) q_j, Y_j of eq. (2) written out here; with `probe_shapes` they read 3L/4
    (the paper's figures), which mode 1 barely moves (its node is at 0.736 L)."""
    link = params.link
    r = constants.omega.shape[1]
    shapes_by_hand = mode_shape(pinned_free_roots(r), [link.length, 0.75 * link.length],
                                link.mass, link.length)  # fmt: skip
    tip = np.asarray(constants.tip_shapes)
    np.testing.assert_allclose(tip, np.broadcast_to(shapes_by_hand[0], (3, r)), rtol=1e-10)
    rng = np.random.default_rng(3)
    amp = np.array([1e-5, 3e-6, 1e-6, 3e-7, 1e-7])[:r]  # mode-1-dominated, as the plant
    freqs = np.array([92.5, 241.3, 503.0, 860.0, 1316.0])[:r]
    decay = np.where(MOTION, 1.0, np.exp(-20.0 * (T - T_STOP)))
    q = np.stack(
        [amp * np.sin(2 * np.pi * freqs * T[:, None] + rng.uniform(0, 6, r)) * decay[:, None]
         for _ in range(3)], axis=1,
    )  # (N, 3, r)  # fmt: skip
    w_tip = np.einsum("nlr,r->nl", q, shapes_by_hand[0])
    peak_ref = np.abs(w_tip[~MOTION]).max(axis=0) * 2  # a reference with twice the peak
    ref = Reference(residual_peak_m=peak_ref, frequencies_hz=(F1, F2))
    arrays = dict(t=T, q=q, q_dot=np.gradient(q, DT, axis=0), v_act=np.zeros((N, 3, 3)),
                  w_patch=np.zeros((N, 3, 3)), q_hat=None)  # fmt: skip
    m = rollout_metrics(
        T, q, arrays["q_dot"], arrays["v_act"], arrays["w_patch"], None,
        omega=np.asarray(constants.omega), shapes=tip, motion_end_s=T_STOP, reference=ref,
    )  # fmt: skip
    for i in range(3):
        w = w_tip[:, i]
        assert m[f"rms_motion_mm.link{i + 1}"] == pytest.approx(
            1e3 * np.sqrt(np.mean(w[MOTION] ** 2)), rel=1e-12
        )
        assert m[f"rms_residual_mm.link{i + 1}"] == pytest.approx(
            1e3 * np.sqrt(np.mean(w[~MOTION] ** 2)), rel=1e-12
        )
        assert m[f"peak_residual_mm.link{i + 1}"] == pytest.approx(
            1e3 * np.abs(w[~MOTION]).max(), rel=1e-12
        )
        above = np.flatnonzero(np.abs(w[~MOTION]) > 0.05 * peak_ref[i])
        assert m[f"settling_s.link{i + 1}"] == pytest.approx(T[~MOTION][above[-1]] - T_STOP)
    # The same run read at 3L/4: the paper's probe, a different (smaller) number.
    at_probe = rollout_metrics(
        T, q, arrays["q_dot"], arrays["v_act"], arrays["w_patch"], None,
        omega=np.asarray(constants.omega), shapes=np.asarray(constants.probe_shapes),
        motion_end_s=T_STOP, reference=ref,
    )  # fmt: skip
    w_probe = np.einsum("nlr,r->nl", q, shapes_by_hand[1])
    assert at_probe["rms_motion_mm.link1"] == pytest.approx(
        1e3 * np.sqrt(np.mean(w_probe[MOTION, 0] ** 2)), rel=1e-10
    )
    assert at_probe["rms_motion_mm"] < 0.5 * m["rms_motion_mm"]


def test_shapes_keyword_and_its_old_name():
    """`probe_shapes=` is the old name of `shapes=`: the same numbers; both or neither
    is refused."""
    arrays = run(1e-4 * np.tile(tone(10.0)[:, None], 3))
    args = [arrays[k] for k in ("t", "q", "q_dot", "v_act", "w_patch", "q_hat")]
    kwargs = dict(omega=OMEGA, motion_end_s=T_STOP, reference=REF)
    new = rollout_metrics(*args, shapes=PROBE, **kwargs)
    assert rollout_metrics(*args, probe_shapes=PROBE, **kwargs) == new
    for wrong in ({}, {"shapes": PROBE, "probe_shapes": PROBE}):
        with pytest.raises(TypeError, match="shapes="):
            rollout_metrics(*args, **wrong, **kwargs)
    ref = reference_from_uncontrolled(T, arrays["q"], None, probe_shapes=PROBE,
                                      motion_end_s=T_STOP, frequencies_hz=(F1, F2))  # fmt: skip
    np.testing.assert_allclose(ref.residual_peak_m, 1e-4 * np.abs(tone(10.0)[~MOTION]).max())


# --------------------------------------------------------------------------------------
# Losses and the score
# --------------------------------------------------------------------------------------


def period_costs(seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(0.0, 1e-3, N), rng.uniform(0.0, 1e-4, N)


def test_loss_keys_of_constructed_period_costs():
    """loss_vib = Σ vibration costs; loss_motion / loss_residual the periods starting
    before / at or after the stop (or as `residual` says); loss = loss_vib + Σ voltage."""
    vib, volt = period_costs()
    got = loss_metrics(PeriodCosts(vib, volt), T, T_STOP)
    assert got["loss_vib"] == pytest.approx(math.fsum(vib), rel=1e-13)
    assert got["loss_motion"] == pytest.approx(math.fsum(vib[:400]), rel=1e-13)
    assert got["loss_residual"] == pytest.approx(math.fsum(vib[400:]), rel=1e-13)
    assert got["loss"] == pytest.approx(math.fsum(vib) + math.fsum(volt), rel=1e-13)
    assert got["loss_motion"] + got["loss_residual"] == pytest.approx(got["loss_vib"], rel=1e-13)
    # The kernel's own phase (e.g. a stop between samples: the straddling period is motion).
    residual = T >= T_STOP + 0.5 * DT
    split = loss_metrics(PeriodCosts(vib, None, residual), T, T_STOP)
    assert split["loss"] is None
    assert split["loss_residual"] == pytest.approx(math.fsum(vib[401:]), rel=1e-13)
    with pytest.raises(ValueError, match="period costs"):
        loss_metrics(PeriodCosts(vib[:-1]), T, T_STOP)
    with pytest.raises(ValueError, match="bool"):
        PeriodCosts(vib, None, residual.astype(float))


def test_score_and_losses_in_rollout_metrics():
    """score = loss_vib / the reference's; exactly 1 for the reference run itself; None
    without costs or without the reference's loss_vib; no per-link loss keys."""
    vib, volt = period_costs()
    arrays = run(1e-4 * np.tile(tone(10.0)[:, None], 3))
    ref = reference_from_uncontrolled(
        T, arrays["q"], None, shapes=PROBE, motion_end_s=T_STOP, frequencies_hz=(F1, F2),
        costs=PeriodCosts(vib, np.zeros(N)),
    )  # fmt: skip
    assert ref.loss_vib == loss_metrics(PeriodCosts(vib), T, T_STOP)["loss_vib"]
    itself = metrics(arrays, ref, costs=PeriodCosts(vib, np.zeros(N)))
    assert itself["score"] == 1.0 and itself["loss"] == itself["loss_vib"]
    half = metrics(arrays, ref, costs=PeriodCosts(0.5 * vib, volt))
    assert half["score"] == pytest.approx(0.5, rel=1e-13)
    assert half["loss"] == pytest.approx(0.5 * math.fsum(vib) + math.fsum(volt), rel=1e-13)
    assert metrics(arrays, REF, costs=PeriodCosts(vib))["score"] is None  # REF: no loss_vib
    plain = metrics(arrays)
    assert all(plain[k] is None for k in (*LOSS_KEYS, "score"))
    assert not any(k.startswith(("loss", "score")) and ".link" in k for k in metric_keys())
    assert TABLE_KEYS == ("loss", *METRIC_KEYS) and "loss" not in METRIC_KEYS
    with pytest.raises(ValueError, match="loss_vib"):
        Reference(np.full(3, 1e-4), (F1, F2), loss_vib=0.0)


def test_quasi_static_share_of_constructed_records():
    """qs_share = sqrt(Σ w_qs²) / sqrt(Σ w²) over the motion samples: a quasi-static
    part a·w gives a (per link, and pooled over the links weighted by their w²)."""
    a = np.array([0.9, 0.5, 0.1])
    w = np.where(MOTION[:, None], [1e-4, 2e-4, 3e-4] * tone(10.0)[:, None], 7.0)
    q = (w / C)[..., None]  # (N, 3, 1); the residual's 7 m is ignored
    got = quasi_static_share(T, q, a[:, None] * q, PROBE, T_STOP)
    for i in range(3):
        assert got[f"qs_share.link{i + 1}"] == pytest.approx(a[i], rel=1e-12)
    pooled = math.sqrt(np.sum(a**2 * np.array([1, 4, 9])) / 14)
    assert got["qs_share"] == pytest.approx(pooled, rel=1e-12)
    assert NO_CONTROL_KEYS == ("qs_share",)
    with pytest.raises(ValueError, match="non-zero deflection"):
        quasi_static_share(T, 0 * q, q, PROBE, T_STOP)


def test_bound_fraction_pooled_budget_and_bootstrap():
    assert bound_fraction(0.6, 0.2, 1.0) == pytest.approx(0.5)
    assert bound_fraction(1.0, 1.0, 0.0) == 0.0  # zero voltage: 0 by convention
    assert bound_fraction(1.0 + 1e-12, 1.0, 0.0) == 0.0
    with pytest.raises(ValueError, match="headroom"):
        bound_fraction(0.9, 1.0, 0.5)
    assert pooled_v_rms([3.0, 4.0]) == pytest.approx(math.sqrt(12.5))
    assert pooled_v_rms([0.0, 0.0]) == 0.0
    # Percentile bootstrap of the mean: seeded, reproducible, contains the mean.
    values = np.random.default_rng(4).uniform(0.6, 1.0, 12)
    low, high = bootstrap_interval(values, seed=7)
    assert (low, high) == bootstrap_interval(values, seed=7)
    assert (low, high) != bootstrap_interval(values, seed=8)
    assert low < values.mean() < high
    spread = values.std() / math.sqrt(values.size)  # about ±1.96 standard errors
    assert 2.5 * spread < high - low < 5.5 * spread
    # Closed forms: one member gives [x, x]; two give [a, b] (resampled means a, (a+b)/2,
    # b with probabilities 1/4, 1/2, 1/4: the 2.5 % and 97.5 % quantiles are a and b).
    assert bootstrap_interval([0.7]) == (0.7, 0.7)
    assert bootstrap_interval([0.2, 0.8]) == pytest.approx((0.2, 0.8))


# --------------------------------------------------------------------------------------
# Divergence: the saturated limit cycle
# --------------------------------------------------------------------------------------

V_SAT = 150.0
N_RESIDUAL = int((~MOTION).sum())  # 600


def pinned(count, level=V_SAT, start=400, link=1, patch=2):
    """v_act with one patch at `level` for `count` samples from `start`, 20 V elsewhere."""
    v = np.full((N, 3, 3), 20.0)
    v[start : start + count, link, patch] = level
    return v


def test_limit_cycle_on_a_constructed_saturated_record():
    """A patch at ±V_sat on more than 10 % of the residual samples (60 of 600) is a
    saturated limit cycle, flagged at the sample where its count passes 60; 60 samples,
    saturation during the motion, or 149.9 V are not; V_sat (1 − 1e−13) counts."""
    arrays = run(1e-4 * np.tile(tone(F1)[:, None], 3))
    assert N_RESIDUAL == 600
    v = pinned(61)  # patch (1, 2): its 61st pinned sample is 460
    # Another patch, at −V_sat every other sample from 420: its 61st is 541, later.
    v[420:, 0, 0] = np.where(np.arange(N - 420) % 2, -V_SAT, 20.0)
    assert find_limit_cycle(T, pinned(61), V_SAT, T_STOP) == pytest.approx(T[460])
    assert find_limit_cycle(T, pinned(60), V_SAT, T_STOP) is None
    assert find_limit_cycle(T, pinned(300, start=0), V_SAT, T_STOP) is None  # 0 residual
    assert find_limit_cycle(T, pinned(100, level=149.9), V_SAT, T_STOP) is None
    assert find_limit_cycle(T, pinned(61, level=-V_SAT * (1 - 1e-13)), V_SAT, T_STOP) is not None
    assert find_limit_cycle(T, v, V_SAT, T_STOP) == pytest.approx(T[460])  # the earlier
    v[:, 1, 2] = 20.0
    assert find_limit_cycle(T, v, V_SAT, T_STOP) == pytest.approx(T[541])
    v = pinned(61)
    m = metrics(dict(arrays, v_act=v), v_saturation=V_SAT)
    assert m["diverged"] is True and m["diverged_reason"] == DIVERGENCE_REASONS[2]
    assert m["diverged_at_s"] == pytest.approx(T[460])
    assert all(m[k] is None for k in metric_keys())
    fine = metrics(dict(arrays, v_act=pinned(60)), v_saturation=V_SAT)
    assert fine["diverged"] is False and fine["diverged_reason"] is None
    assert fine["v_peak"] == V_SAT
    unchecked = metrics(dict(arrays, v_act=v))  # no v_saturation: no check, no reason key
    assert unchecked["diverged"] is False and "diverged_reason" not in unchecked


def test_divergence_reasons_and_the_earlier_one():
    arrays = run(1e-4 * np.tile(tone(F1)[:, None], 3))
    w_patch = arrays["w_patch"].copy()
    w_patch[700, 0, 1] = 6e-3
    args = dict(v_act=pinned(61), v_saturation=V_SAT, motion_end_s=T_STOP)
    assert divergence(T, w_patch, arrays["q"], **args) == (
        pytest.approx(T[460]), DIVERGENCE_REASONS[2],
    )  # fmt: skip
    w_patch[430, 0, 1] = 6e-3
    assert divergence(T, w_patch, arrays["q"], **args) == (
        pytest.approx(T[430]), DIVERGENCE_REASONS[1],
    )  # fmt: skip
    q = arrays["q"].copy()
    q[10, 2, 0] = np.nan
    assert divergence(T, w_patch, q, **args) == (pytest.approx(T[10]), DIVERGENCE_REASONS[0])
    assert find_divergence(T, w_patch, q) == pytest.approx(T[10])
    with pytest.raises(ValueError, match="limit-cycle"):
        divergence(T, w_patch, q, v_saturation=V_SAT)


def test_summarize_adds_the_interval_the_pooled_budget_and_settled_share():
    runs = [
        {"diverged": False, "diverged_at_s": None, "diverged_reason": None,
         "score": s, "v_rms": v, "settling_s": st}
        for s, v, st in ((0.5, 1.0, 0.1), (0.7, 2.0, math.inf), (0.9, 2.0, 0.3))
    ] + [{"diverged": True, "diverged_at_s": 1.2, "diverged_reason": DIVERGENCE_REASONS[2],
          "score": None, "v_rms": None, "settling_s": None}]  # fmt: skip
    s = summarize(runs, seed=3)
    assert s["n_runs"] == 4 and s["n_diverged"] == 1 and "diverged_reason" not in s
    assert s["score"] == pytest.approx(0.7)
    assert (s["score.ci_low"], s["score.ci_high"]) == bootstrap_interval([0.5, 0.7, 0.9], seed=3)
    assert s["score.ci_low"] <= s["score"] <= s["score.ci_high"]
    assert summarize(runs, seed=3) == s
    assert s["v_rms.pooled"] == pytest.approx(math.sqrt(3.0))
    assert s["settling_s"] == math.inf and s["settling_s.median"] == 0.3
    assert s["settling_s.settled"] == pytest.approx(2 / 3)

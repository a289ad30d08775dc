"""OSI (seed method) on the toy actuator: convergence, robustness, safeguards, plant change.

Plant (tests.kits.toy.ToyActuator): first-order lag 12 ms + 2 ms pure delay at 1 kHz.
Its discrete transfer function (1−a) z⁻³ / (1 − a z⁻¹), a = exp(−1/12), has a low-frequency delay
of 3 + a/(1−a) = 14.5 samples = 14.5 ms. Target: a 1.5 Hz, 5 % SDOF oscillator under synthetic
band-limited ground motion, 20 mm peak, 20 s. For a narrow-band 1.5 Hz signal a pure lag τ gives
J2 ≈ 100·2 sin(πfτ) ≈ 100·ωτ = 13.7 % (τ = 14.5 ms).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from controller.compensation import create
from controller.compensation.osi import OnlineSystemIdentification
from controller.reports.metrics import nrms_error_pct as j2_percent
from controller.reports.metrics import tracking_delay_s
from rths_common.errors import ConfigError
from tests.kits.toy import ToyActuator, earthquake_like_target, simulate

DT_S = 1e-3
PLANT_DELAY_S = 0.003 + math.exp(-1 / 12) / (1 - math.exp(-1 / 12)) * DT_S  # 14.5 ms, see above
STEADY = slice(10_000, None)  # second half of the 20 s record


@pytest.fixture(scope="module")
def targets() -> dict[int, np.ndarray]:
    return {seed: earthquake_like_target(DT_S, seed=seed) for seed in (0, 1, 2)}


def _run(name: str, params: dict, x_t: np.ndarray, noise_m: float = 0.0, seed: int = 0,
         lag_change=None):
    comp = create(name, DT_S, params)
    plant = ToyActuator(DT_S, noise_m=noise_m, seed=seed + 100)
    cmd, pos = simulate(comp, x_t, plant, lag_change=lag_change)
    return comp, cmd, pos


def test_uncompensated_plant_lags_by_its_analytic_delay(targets):
    x_t = targets[0]
    _, _, pos = _run("none", {}, x_t)
    delay = tracking_delay_s(pos[STEADY], x_t[STEADY], DT_S)[0]
    # cross-correlation delay of a linear low-pass at 1.5 Hz is its low-frequency delay within
    # half a sample (higher-order phase terms are (ωτ)³-small: < 0.1 ms here)
    assert delay == pytest.approx(PLANT_DELAY_S, abs=0.5e-3)
    # narrow-band estimate 100·ωτ = 13.7 %; the record has energy from ~1 to 2 Hz → ±30 %
    assert 0.7 * 13.7 < j2_percent(pos[STEADY], x_t[STEADY]) < 1.3 * 13.7


@pytest.mark.parametrize("n_u", [3, 4, 6])
@pytest.mark.parametrize("seed", [0, 1])
def test_osi_converges_to_small_error_and_no_delay(targets, n_u, seed):
    # the claim of docs/osi.md for this plant (J2 steady 0.15-0.37 % over n_u, seeds, noise) with
    # margin: J2 <= 0.5 %, and DESIGN §9's |J1| <= 0.5 ms, with the seed's reading K = D = 16,
    # lambda = 0.98; transducer noise 5 µm rms (DESIGN §4 LVDT chain)
    x_t = targets[seed]
    comp, _, pos = _run("osi", {"k_lag": 16, "id_delay": 16, "n_u": n_u, "lambda": 0.98}, x_t, noise_m=5e-6,
                        seed=seed)
    j2 = j2_percent(pos[STEADY], x_t[STEADY])
    delay = tracking_delay_s(pos[STEADY], x_t[STEADY], DT_S)[0]
    assert j2 <= 0.5
    assert abs(delay) <= 0.5e-3
    diag = comp.diagnostics()
    assert diag["healthy"] == 1.0 and diag["fallbacks"] == 0.0
    # the identified quasi-static lead matches the plant delay (Δu ≈ τ v), within 1 ms
    assert diag["est_delay_s"] == pytest.approx(PLANT_DELAY_S, abs=1e-3)


@pytest.mark.parametrize("params", [{"n_u": 3}, {"n_u": 6}, {"n_u": 4, "lambda": 0.96}])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_osi_never_ends_worse_than_uncompensated(targets, params, seed):
    x_t = targets[seed]
    noise_m = 2e-5  # 4x the default LVDT noise
    _, _, pos_none = _run("none", {}, x_t, noise_m=noise_m, seed=seed)
    _, _, pos_osi = _run("osi", params, x_t, noise_m=noise_m, seed=seed)
    # "never worse" as docs/osi.md claims it: at most 0.1 x the uncompensated J2, over the whole
    # run (start-up included), the second half and the last quarter
    for part in (slice(None), STEADY, slice(15_000, None)):
        assert j2_percent(pos_osi[part], x_t[part]) <= 0.1 * j2_percent(pos_none[part], x_t[part])


def test_forced_divergence_falls_back_and_stays_bounded(targets):
    # a deliberately unstable setting: tiny forgetting factor, huge covariance on every group, no
    # trace limit, 0.1 mm noise. The safeguards must take over; the output must stay finite and
    # within the Δu bound du_vel_factor*K*dt*peak|v| of the target.
    x_t = targets[0]
    params = {"forgetting_factor": 0.5, "p0": 1e8, "p0_ar_ratio": 1.0, "trace_max": 1e12}
    comp = create("osi", DT_S, params)
    plant = ToyActuator(DT_S, noise_m=1e-4, seed=7)
    du = np.empty(x_t.size)
    healthy = np.empty(x_t.size)
    for i, target in enumerate(x_t):
        u = comp.step(float(target), plant.measure())
        plant.advance(u)
        assert math.isfinite(u)
        du[i] = u - target
        healthy[i] = comp.diagnostics()["healthy"]
    v_peak = np.max(np.abs(np.diff(x_t))) / DT_S
    lead_steps = max(comp.params.k_lag, math.ceil(comp.params.lag_s / DT_S - 1e-9))  # max(K, D) = 15
    bound = 2.0 * lead_steps * DT_S * v_peak  # default du_vel_factor = 2
    assert np.max(np.abs(du)) <= bound * (1 + 1e-9)
    diag = comp.diagnostics()
    assert diag["fallbacks"] >= 1
    assert np.any(healthy == 0.0)
    # after max_reengage (3) re-engagements it stays uncompensated: the command is the target
    assert diag["fallbacks"] == 4.0 and diag["healthy"] == 0.0
    last_fb = np.flatnonzero(healthy == 1.0)[-1] + 1
    ramp = int(0.1 / DT_S)  # fallback_ramp_s
    assert last_fb < x_t.size - 2 * ramp
    assert np.all(du[last_fb + ramp:] == 0.0)


def test_stuck_sensor_triggers_the_rms_health_fallback(targets):
    # at 10 s the transducer freezes: e = u_c - const grows far beyond D*dt*rms(v) (the error a
    # 15 ms lag would give). The monitor (running mean squares, time constant 0.5 s) must fall back
    # within that time constant; each re-engagement (after reengage_s = 1 s) fails again, and after
    # max_reengage = 3 of them the compensator stays off: Δu exactly 0 once the 0.1 s ramp is over.
    x_t = targets[1]
    comp = create("osi", DT_S, {})
    plant = ToyActuator(DT_S)
    frozen = None
    du = np.empty(x_t.size)
    healthy = np.empty(x_t.size)
    for i, target in enumerate(x_t):
        if i == 10_000:
            frozen = plant.measure()
        measured = plant.measure() if frozen is None else frozen
        u = comp.step(float(target), measured)
        plant.advance(u)
        du[i] = u - target
        healthy[i] = comp.diagnostics()["healthy"]
    assert np.all(healthy[:10_000] == 1.0)
    first_fallback = np.flatnonzero(healthy == 0.0)[0]
    assert 10_000 < first_fallback <= 10_500
    assert comp.diagnostics()["fallbacks"] == 4.0
    last_fallback = np.flatnonzero(healthy == 1.0)[-1] + 1
    assert np.all(du[last_fallback + 100:] == 0.0)
    assert np.max(np.abs(du[10_000:])) <= np.max(np.abs(du[:10_000]))


def test_diagnostics_report_the_current_estimate_through_fallbacks_and_restarts(targets):
    # stuck transducer at 10 s: fallbacks freeze θ and restarts set θ = 0, P = P(0) without a
    # parameter update; theta_norm and cov_trace must follow the estimate every cycle (they were
    # cached per (updates, fallbacks) and kept the old figures after a restart)
    x_t = targets[1]
    comp = create("osi", DT_S, {})
    plant = ToyActuator(DT_S)
    frozen = None
    stale = 0
    for i, target in enumerate(x_t):
        if i == 10_000:
            frozen = plant.measure()
        u = comp.step(float(target), plant.measure() if frozen is None else frozen)
        plant.advance(u)
        d = comp.diagnostics()
        if (d["theta_norm"] != pytest.approx(float(np.linalg.norm(comp._theta)), rel=1e-12, abs=1e-300)
                or d["cov_trace"] != pytest.approx(float(np.trace(comp._P)), rel=1e-12)):
            stale += 1
    assert comp.diagnostics()["fallbacks"] == 4.0
    assert stale == 0
    # it ends off, at the initial state: θ(0) (the lead of D: b_i = D/(K n_u), |θ(0)| = D/(K √n_u)),
    # trace P(0) = p0·n_u·(1 + 2·p0_ar_ratio)
    p = comp.params
    assert p.initial_lead
    assert comp.diagnostics()["theta_norm"] == pytest.approx(15 / (2 * math.sqrt(p.n_u)), rel=1e-12)
    assert comp.diagnostics()["cov_trace"] == pytest.approx(p.p0 * p.n_u * (1 + 2 * p.p0_ar_ratio), rel=1e-12)


def test_plant_change_reconverges(targets):
    # lag 12 -> 18 ms at 8 s (total delay 14.5 -> 20.5 ms, beyond K*dt = 16 ms: seed Eq. 3 is then
    # violated, so full convergence is not guaranteed). Uncompensated J2 afterwards ≈ 100·ωτ = 19 %.
    for seed in (0, 1, 2):
        x_t = targets[seed]
        _, _, pos_none = _run("none", {}, x_t, noise_m=5e-6, seed=seed,
                              lag_change=(8_000, 0.018))
        _, _, pos = _run("osi", {}, x_t, noise_m=5e-6, seed=seed, lag_change=(8_000, 0.018))
        after = slice(8_000, 10_000)
        steady = slice(12_000, None)
        j2_after = j2_percent(pos[after], x_t[after])
        j2_steady = j2_percent(pos[steady], x_t[steady])
        j2_none = j2_percent(pos_none[steady], x_t[steady])
        # within 2 s of the change the error is back to a fraction of the uncompensated one and in
        # steady state it is well below it: re-identification worked (a frozen model would keep the
        # 6 ms of lag the change added: J2 ≈ 100·ω·6 ms = 5.7 %)
        assert j2_after < 0.4 * j2_none
        assert j2_steady < 3.0
        assert abs(tracking_delay_s(pos[steady], x_t[steady], DT_S)[0]) < 3e-3


def test_nan_measurement_keeps_output_finite_and_skips_identification(targets):
    x_t = targets[0]
    comp = create("osi", DT_S, {})
    plant = ToyActuator(DT_S)
    for i, target in enumerate(x_t[:6000]):
        measured = float("nan") if 3000 <= i < 3050 else plant.measure()
        u = comp.step(float(target), measured)
        assert math.isfinite(u)
        plant.advance(u)
    diag = comp.diagnostics()
    assert diag["nan_inputs"] == 50.0
    assert all(math.isfinite(v) for v in diag.values())


def test_excitation_gate_freezes_updates_at_rest():
    comp = create("osi", DT_S, {})
    for _ in range(5000):
        comp.step(1e-5, 0.0)  # constant 10 µm target: no velocity, below the amplitude gate
    diag = comp.diagnostics()
    assert diag["updates"] == 0.0 and diag["gated"] == 1.0
    assert diag["delta_u_m"] == 0.0


def test_trace_ratchet_keeps_covariance_bounded(targets):
    comp = create("osi", DT_S, {"n_u": 3})
    start = comp.diagnostics()["cov_trace"]
    lowest = start
    plant = ToyActuator(DT_S)
    for target in targets[0]:
        plant.advance(comp.step(float(target), plant.measure()))
        tr = comp.diagnostics()["cov_trace"]
        # never above max(trace_max, lowest so far)
        assert tr <= max(20.0, lowest) * (1 + 1e-12)  # default trace_max = 20
        lowest = min(lowest, tr)


def test_eq4_blend_is_linear_between_updates(targets):
    comp = create("osi", DT_S, {"n_u": 3, "k_lag": 16})
    plant = ToyActuator(DT_S)
    for target in targets[0][:4000]:
        plant.advance(comp.step(float(target), plant.measure()))
    K = 16
    assert comp._n % K == 0  # 4000 = 250 K: next step performs an update
    blends = []
    for target in targets[0][4000:4000 + K]:
        plant.advance(comp.step(float(target), plant.measure()))
        blends.append(comp._theta_blend.copy())
    prev, new = comp._theta_prev, comp._theta
    for jj, blend in enumerate(blends, start=1):
        np.testing.assert_allclose(blend, (1 - jj / K) * prev + (jj / K) * new, atol=1e-9)


def test_config_errors_name_the_parameter():
    with pytest.raises(ConfigError, match="k_lag"):
        OnlineSystemIdentification(DT_S, k_lag=0)
    with pytest.raises(ConfigError, match="forgetting_factor"):
        OnlineSystemIdentification(DT_S, forgetting_factor=1.5)
    with pytest.raises(ConfigError, match="lambda"):
        OnlineSystemIdentification(DT_S, **{"lambda": 0.98, "forgetting_factor": 0.98})
    with pytest.raises(ConfigError, match="dt_s"):
        OnlineSystemIdentification(0.0)


def test_velocity_filter_is_a_2nd_order_butterworth_and_checked():
    from scipy import signal

    from controller.compensation.osi_params import butter2_lowpass_sos

    for f in (10.0, 20.0, 40.0):
        np.testing.assert_allclose(butter2_lowpass_sos(f, DT_S), signal.butter(2, f, fs=1 / DT_S, output="sos"),
                                   rtol=1e-12, atol=1e-15)
    with pytest.raises(ConfigError, match="velocity_filter_hz"):
        create("osi", DT_S, {"velocity_filter_hz": 600.0})  # above Nyquist (500 Hz)



def test_velocity_notch_is_scipys_iirnotch_and_checked():
    from scipy import signal

    from controller.compensation.osi_params import velocity_notch_sos

    b, a = signal.iirnotch(96.0, 1.0, fs=1 / DT_S)
    sos = velocity_notch_sos(96.0, 1.0, DT_S)
    w, h = signal.sosfreqz(sos, worN=[3.0, 96.0], fs=1 / DT_S)
    _, h_ref = signal.freqz(b, a, worN=[3.0, 96.0], fs=1 / DT_S)
    np.testing.assert_allclose(h, h_ref, rtol=1e-10, atol=1e-12)
    # zero at the notch; at a structural 3 Hz almost no gain or phase change (what makes it better than
    # a 20 Hz low-pass in the hybrid loop): |H| within 0.1 %, phase within 2 degrees (= 1.9 ms at 3 Hz)
    assert abs(h[1]) < 1e-9
    assert abs(abs(h[0]) - 1.0) < 1e-3 and abs(np.angle(h[0], deg=True)) < 2.0
    with pytest.raises(ConfigError, match="velocity_notch_hz"):
        create("osi", DT_S, {"velocity_notch_hz": 500.0})  # at Nyquist
    with pytest.raises(ConfigError, match="velocity_notch_q"):
        create("osi", DT_S, {"velocity_notch_hz": 96.0, "velocity_notch_q": 0.0})


def test_velocity_notch_removes_a_96_hz_component_from_the_regressor():
    t = np.arange(4000) * DT_S
    target = 0.005 * np.sin(2 * np.pi * 2.0 * t) + 2e-6 * np.sin(2 * np.pi * 96.0 * t)
    rows = {}
    for notch in (0.0, 96.0):
        comp = create("osi", DT_S, {"velocity_notch_hz": notch})
        v = []
        for x in target:
            comp.step(float(x), float(x))
            v.append(comp._hist[comp._n % comp._L + comp._L - 1, 1])  # row just stored: v*K*dt/A
        rows[notch] = np.asarray(v[1000:])
    spectrum = {k: np.abs(np.fft.rfft(r)) for k, r in rows.items()}
    f = np.fft.rfftfreq(len(rows[0.0]), DT_S)
    i96 = int(np.argmin(np.abs(f - 96.0)))
    i2 = int(np.argmin(np.abs(f - 2.0)))
    # the 96 Hz line (gain b*omega = 603 times larger in v than in x) is cut by more than 40 dB,
    # the 2 Hz line kept within 1 %
    assert spectrum[96.0][i96] < 0.01 * spectrum[0.0][i96]
    assert abs(spectrum[96.0][i2] / spectrum[0.0][i2] - 1.0) < 0.01


def test_id_delay_zero_is_seed_eq3_applied_to_lag_s(targets):
    # D = ceil(lag_s/dt): the registered defaults (K 2, lag_s 15 ms) are K 2 with D 15, and a lag
    # that is not a whole number of sub-steps rounds up (Eq. 3: D*dt >= the lag)
    x_t = targets[0][:6000]
    _, cmd_default, _ = _run("osi", {}, x_t, noise_m=5e-6)
    _, cmd_explicit, _ = _run("osi", {"k_lag": 2, "id_delay": 15}, x_t, noise_m=5e-6)
    np.testing.assert_array_equal(cmd_default, cmd_explicit)
    _, cmd_lag, _ = _run("osi", {"k_lag": 16, "lag_s": 0.0153}, x_t, noise_m=5e-6)
    _, cmd_d16, _ = _run("osi", {"k_lag": 16, "id_delay": 16}, x_t, noise_m=5e-6)
    np.testing.assert_array_equal(cmd_lag, cmd_d16)


@pytest.mark.parametrize("seed", [0, 1])
def test_short_update_interval_with_identification_delay_beats_k_at_the_lag(targets, seed):
    # K = 2 (updates every 2 sub-steps, regressor lags 2..12 ms) with the regression target paired at
    # D = 15 >= the 14.5 ms plant delay (seed Eq. 3 applied to D): the model predicts K + lag ahead
    # instead of 2 x lag, so it must track at least as well as K = 16 and identify the same lead.
    # Without the lead bound scaled by max(K, D) it would be clipped to 2 * 2 ms * |v|, far short.
    x_t = targets[seed]
    comp, _, pos = _run("osi", {"k_lag": 2, "id_delay": 15}, x_t, noise_m=5e-6, seed=seed)
    _, _, pos_k16 = _run("osi", {"k_lag": 16, "id_delay": 16}, x_t, noise_m=5e-6, seed=seed)
    j2 = j2_percent(pos[STEADY], x_t[STEADY])
    assert j2 <= j2_percent(pos_k16[STEADY], x_t[STEADY])
    assert abs(tracking_delay_s(pos[STEADY], x_t[STEADY], DT_S)[0]) <= 1e-3
    diag = comp.diagnostics()
    assert diag["healthy"] == 1.0 and diag["fallbacks"] == 0.0
    assert diag["est_delay_s"] == pytest.approx(PLANT_DELAY_S, abs=1e-3)


@pytest.mark.parametrize("params, delay", [
    ({"k_lag": 16, "id_delay": 16}, 16),
    ({"k_lag": 15, "id_delay": 15, "normalize": False, "gate_vel_m_per_s": 0.0, "gate_disp_m": 0.0}, 15),
    ({"k_lag": 2, "id_delay": 15}, 15),
], ids=["K16", "as-published", "K2-D15"])
def test_pure_delay_converges_to_the_ideal_compensation(params, delay):
    # actuator = a pure delay of D samples (u_m(n) = u_ctrl(n - D)): the ideal compensation is known
    # exactly, Δu*(n) = u_c(n + D) − u_c(n) (docs/osi.md, regression target). The target (two sines,
    # 1 and 2.3 Hz) is exactly predictable from its past, so identification can reach Δu*. The
    # tracking error is e(n) = Δu*(n − D) − Δu(n − D), so rms(Δu − Δu*) / σ(u_c) is J2/100: the
    # DESIGN §9 claim J2 ≤ 1 % bounds it; and Δu must be Δu* to within 5 % (θ = 0 would be 100 %).
    n = 20_000
    t = np.arange(n) * DT_S
    x_t = np.clip(t, 0.0, 1.0) * (0.010 * np.sin(2 * np.pi * 1.0 * t) + 0.004 * np.sin(2 * np.pi * 2.3 * t + 0.4))
    comp = create("osi", DT_S, params)
    pipe = np.zeros(delay)
    du = np.empty(n)
    for i in range(n):
        u = comp.step(float(x_t[i]), float(pipe[i % delay]))
        pipe[i % delay] = u  # read back D steps later
        du[i] = u - x_t[i]
    ideal = x_t[delay:] - x_t[:-delay]
    s = slice(10_000, n - delay)
    err_rms = float(np.sqrt(np.mean((du[s] - ideal[s]) ** 2)))
    assert err_rms <= 0.01 * float(np.std(x_t[s]))
    assert err_rms <= 0.05 * float(np.sqrt(np.mean(ideal[s] ** 2)))
    assert comp.diagnostics()["fallbacks"] == 0.0


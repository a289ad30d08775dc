"""Offline tools on the plant without a bus: open-loop valve steps and closed-loop P-loop FRFs.

Used by ``rig-sim step`` and ``rig-sim frf`` (wired by the CLI) and by the acceptance tests.
Not a numerical core: it loops over whole runs and can write plots (matplotlib, Agg backend).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from rig_sim.config import RigConfig
from rig_sim.plant import build_plant
from rths_common.delay import tracking_delay_s


def single_bin_response(u: np.ndarray, y: np.ndarray, freq_hz: float, rate_hz: float) -> complex:
    """Complex gain ``Y(f)/U(f)`` from one DFT bin over the given (whole-period) window."""
    t = np.arange(len(u)) / rate_hz
    e = np.exp(-2j * np.pi * freq_hz * t)
    return complex(np.dot(y, e) / np.dot(u, e))


# ------------------------------------------------------------------------------------------------
# valve step
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class StepResult:
    """Open-loop response to a valve-command step applied at ``t = 0`` (after ``pre_s`` of rest)."""

    volts: float
    time_s: np.ndarray
    valve_v: np.ndarray
    current_a: np.ndarray
    spool_norm: np.ndarray
    true_disp_m: np.ndarray
    disp_m: np.ndarray
    vel_m_per_s: np.ndarray
    p_a_pa: np.ndarray
    p_b_pa: np.ndarray
    force_n: np.ndarray
    profile: str = ""


def valve_step(config: RigConfig, volts: float, duration_s: float, *, pre_s: float = 0.005,
               record_step_s: float | None = None, seed: int | None = None) -> StepResult:
    """Apply a valve-command step of ``volts`` for ``duration_s`` and record the plant.

    Parameters
    ----------
    config:
        Rig configuration (either profile).
    volts:
        Step height in V (the U/I converter saturates at its current limit).
    duration_s:
        Length of the step.
    pre_s:
        Rest recorded before the step (time is negative there).
    record_step_s:
        Recording interval; default the internal step (every state change is seen).
    """
    if not duration_s > 0:
        raise ValueError(f"expected duration_s > 0, got {duration_s!r}")
    plant = build_plant(config, seed)
    dt = record_step_s or config.sim.internal_step_s
    n_pre = int(round(pre_s / dt))
    n = n_pre + int(round(duration_s / dt))
    rows = np.empty((n + 1, 10))
    rows[0] = _row(plant.sample(), 0.0)
    for k in range(1, n + 1):
        u = volts if k > n_pre else 0.0
        plant.advance(u, dt)
        rows[k] = _row(plant.sample(), u)
    t = np.arange(n + 1) * dt - n_pre * dt
    return StepResult(float(volts), t, rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3], rows[:, 4],
                      rows[:, 5], rows[:, 6], rows[:, 7], rows[:, 8], config.profile.name)


def _row(s, u: float) -> tuple:
    return (u, s.current_a, s.spool_norm, s.true_disp_m, s.disp_m, s.vel_m_per_s, s.p_a_pa, s.p_b_pa,
            s.force_n, s.time_s)


def step_summary(result: StepResult) -> dict[str, float]:
    """Key figures of a valve step (SI units in the keys) for ``rig-sim step``."""
    t = result.time_s
    after = t >= 0.0
    out: dict[str, float] = {"volts": result.volts, "duration_s": float(t[-1])}
    cur = result.current_a[after]
    if np.any(cur != 0.0):
        final = cur[-1]
        k63 = np.nonzero(np.abs(cur) >= 0.632 * abs(final))[0]
        out["current_final_a"] = float(final)
        if k63.size:
            out["current_63pct_time_s"] = float(t[after][k63[0]])
    spool = result.spool_norm[after]
    if np.any(spool != 0.0):
        out["spool_final_norm"] = float(spool[-1])
        out["spool_peak_norm"] = float(spool[np.argmax(np.abs(spool))])
    v = result.vel_m_per_s[after]
    n_tail = max(1, v.size // 10)
    out["velocity_peak_m_per_s"] = float(v[np.argmax(np.abs(v))])
    out["velocity_last_tenth_mean_m_per_s"] = float(np.mean(v[-n_tail:]))
    out["disp_final_m"] = float(result.true_disp_m[-1])
    out["p_a_max_pa"] = float(np.max(result.p_a_pa))
    out["p_b_max_pa"] = float(np.max(result.p_b_pa))
    out["p_min_pa"] = float(min(np.min(result.p_a_pa), np.min(result.p_b_pa)))
    out["force_peak_n"] = float(result.force_n[np.argmax(np.abs(result.force_n))])
    return out


# ------------------------------------------------------------------------------------------------
# closed-loop frequency response
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FrfResult:
    """Closed-loop (target → measured displacement) frequency response of a discrete P loop."""

    freqs_hz: np.ndarray
    amplitude_ratio: np.ndarray
    phase_deg: np.ndarray
    delay_xcorr_s: np.ndarray      # cross-correlation delay, sub-sample (NaN for chirp bins)
    delay_phase_s: np.ndarray      # −phase/ω
    kp_v_per_v: float
    rate_hz: float
    amplitude_m: float
    overall_delay_xcorr_s: float = math.nan   # chirp: delay of the whole record
    profile: str = ""
    notes: tuple[str, ...] = field(default_factory=tuple)


def _feedback_gain_v_per_m(config: RigConfig) -> float:
    if config.profile.kind == "benchmark":
        return config.benchmark.command_gain_v_per_m
    return config.transducer.gain_v_per_m * config.transducer.amplifier_gain


def run_p_loop(config: RigConfig, kp_v_per_v: float, target_m: np.ndarray, rate_hz: float = 1000.0, *,
               limit_v: float = 10.0, seed: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Run a discrete P displacement loop with one sample of transport delay.

    At tick ``k`` the loop samples ``y(k)`` and computes ``u(k) = sat(K_p K_x (r(k) − y(k)))`` in volts
    (``K_x`` the transducer's V/m); ``u(k)`` is applied from tick ``k+1`` to ``k+2`` (computation/
    transport delay of one sample, as literature §5.2). Returns ``(measured_m, valve_v)``.
    """
    plant = build_plant(config, seed)
    gain = kp_v_per_v * _feedback_gain_v_per_m(config)
    period = 1.0 / rate_hz
    n = len(target_m)
    y = np.empty(n)
    u_out = np.empty(n)
    u_prev = 0.0
    target = [float(v) for v in target_m]
    for k in range(n):
        yk = plant.sample().disp_m
        y[k] = yk
        u = gain * (target[k] - yk)
        u = limit_v if u > limit_v else (-limit_v if u < -limit_v else u)
        plant.advance(u_prev, period)
        u_out[k] = u_prev
        u_prev = u
    return y, u_out


def closed_loop_frf(config: RigConfig, kp_v_per_v: float, freqs_hz: Sequence[float] | None = None, *,
                    chirp: tuple[float, float, float] | None = None, rate_hz: float = 1000.0,
                    amplitude_m: float = 2.0e-3, settle_s: float = 1.0, min_cycles: int = 3,
                    min_window_s: float = 1.0, seed: int | None = None) -> FrfResult:
    """Closed-loop FRF of the discrete P loop, by stepped sines (default) or one chirp.

    Parameters
    ----------
    config:
        Rig configuration.
    kp_v_per_v:
        Proportional gain in V/V (volts of valve command per volt of displacement error).
    freqs_hz:
        Stepped-sine frequencies (default 0.5, 1, 2, 5, 10, 20 Hz). With ``chirp``, the bins at which
        the chirp FRF is reported.
    chirp:
        ``(f0_hz, f1_hz, duration_s)``: one linear chirp instead of stepped sines.
    amplitude_m:
        Target amplitude.
    settle_s, min_cycles, min_window_s:
        Stepped sine: each frequency runs ``settle_s`` (discarded) and then a window of a whole number
        of periods, at least ``min_cycles`` and ``min_window_s`` long.

    Returns
    -------
    FrfResult
        Amplitude ratio and phase (single DFT bin over the window) and the effective delay by
        cross-correlation (:func:`rths_common.delay.tracking_delay_s`, search up to half a period or 100 ms).
    """
    if not kp_v_per_v > 0:
        raise ValueError(f"expected kp_v_per_v > 0, got {kp_v_per_v!r}")
    if chirp is not None:
        return _chirp_frf(config, kp_v_per_v, freqs_hz, chirp, rate_hz, amplitude_m, seed)
    freqs = np.asarray(freqs_hz if freqs_hz is not None else (0.5, 1.0, 2.0, 5.0, 10.0, 20.0), dtype=float)
    if np.any(freqs <= 0) or np.any(freqs >= rate_hz / 2):
        raise ValueError(f"expected 0 < freqs_hz < rate_hz/2 = {rate_hz / 2:g}, got {freqs}")
    amp = np.empty(freqs.size)
    ph = np.empty(freqs.size)
    dx = np.empty(freqs.size)
    for i, f in enumerate(freqs):
        n_settle = int(round(settle_s * rate_hz))
        cycles = max(min_cycles, math.ceil(min_window_s * f))
        n_win = int(round(cycles * rate_hz / f))
        k = np.arange(n_settle + n_win)
        r = amplitude_m * np.sin(2 * np.pi * f * k / rate_hz)
        y, _ = run_p_loop(config, kp_v_per_v, r, rate_hz, seed=seed)
        rw, yw = r[n_settle:], y[n_settle:]
        h = single_bin_response(rw, yw, f, rate_hz)
        amp[i] = abs(h)
        ph[i] = math.degrees(math.atan2(h.imag, h.real))
        dx[i] = tracking_delay_s(yw, rw, 1.0 / rate_hz, max_delay_s=min(0.1, 0.45 / f))[0]
    delay_phase = -np.radians(ph) / (2 * np.pi * freqs)
    return FrfResult(freqs, amp, ph, dx, delay_phase, float(kp_v_per_v), float(rate_hz), float(amplitude_m),
                     profile=config.profile.name)


def frf_rows(result: FrfResult) -> list[dict[str, float]]:
    """One dict per frequency for tables and JSON (``delay_ms``: cross-correlation where measured,
    else −phase/ω)."""
    rows = []
    for f, a, ph, dx, dp in zip(result.freqs_hz, result.amplitude_ratio, result.phase_deg,
                                result.delay_xcorr_s, result.delay_phase_s):
        rows.append({"freq_hz": float(f), "amplitude_ratio": float(a), "phase_deg": float(ph),
                     "delay_ms": float((dx if math.isfinite(dx) else dp) * 1e3),
                     "delay_phase_ms": float(dp * 1e3)})
    return rows


def _chirp_frf(config: RigConfig, kp: float, freqs_hz: Sequence[float] | None,
               chirp: tuple[float, float, float], rate_hz: float, amplitude_m: float,
               seed: int | None) -> FrfResult:
    from scipy import signal

    f0, f1, duration = (float(v) for v in chirp)
    if not (0 < f0 < f1 < rate_hz / 2 and duration > 0):
        raise ValueError(f"expected 0 < f0 < f1 < rate/2 and duration > 0, got {chirp}")
    n = int(round(duration * rate_hz))
    t = np.arange(n) / rate_hz
    r = amplitude_m * signal.chirp(t, f0, duration, f1, method="linear", phi=-90)
    y, _ = run_p_loop(config, kp, r, rate_hz, seed=seed)
    nper = min(n, int(2 ** math.ceil(math.log2(4 * rate_hz / f0))))
    f, pxx = signal.welch(r, rate_hz, nperseg=nper)
    _, pxy = signal.csd(r, y, rate_hz, nperseg=nper)
    h = pxy / np.where(pxx > 0, pxx, np.inf)
    freqs = np.asarray(freqs_hz if freqs_hz is not None else np.geomspace(f0, f1, 12), dtype=float)
    hi = np.interp(freqs, f, h.real) + 1j * np.interp(freqs, f, h.imag)
    ph = np.degrees(np.unwrap(np.angle(hi)))
    return FrfResult(freqs, np.abs(hi), ph, np.full(freqs.size, np.nan), -np.radians(ph) / (2 * np.pi * freqs),
                     float(kp), float(rate_hz), float(amplitude_m),
                     overall_delay_xcorr_s=tracking_delay_s(y, r, 1.0 / rate_hz, max_delay_s=0.1)[0],
                     profile=config.profile.name,
                     notes=(f"linear chirp {f0:g}-{f1:g} Hz over {duration:g} s, Welch H1 estimate",))


def plant_frf(config: RigConfig, freqs_hz: Sequence[float], *, amplitude_v: float = 1.0,
              rate_hz: float = 1000.0, settle_s: float = 1.5, min_window_s: float = 1.0,
              seed: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Open-loop FRF valve volts → measured displacement (m/V) by stepped sines through ``advance``.

    The command is sampled at ``rate_hz`` and held (as the node does), so the result contains the
    hold's ``sinc(ωT/2)·e^{−jωT/2}``; returns ``(freqs_hz, H)``.
    """
    freqs = np.asarray(freqs_hz, dtype=float)
    out = np.empty(freqs.size, dtype=complex)
    period = 1.0 / rate_hz
    for i, f in enumerate(freqs):
        plant = build_plant(config, seed)
        n_settle = int(round(settle_s * rate_hz))
        n_win = int(round(max(1, math.ceil(min_window_s * f)) * rate_hz / f))
        k = np.arange(n_settle + n_win)
        u = amplitude_v * np.sin(2 * np.pi * f * k * period)
        y = np.empty(k.size)
        for j, uj in enumerate(u):
            plant.advance(float(uj), period)
            y[j] = plant.sample().disp_m
        # y[j] is the response at t=(j+1)T to the command held over [jT, (j+1)T)
        out[i] = single_bin_response(u[n_settle:], y[n_settle:], f, rate_hz) * np.exp(-2j * np.pi * f * period)
    return freqs, out


# ------------------------------------------------------------------------------------------------
# plots
# ------------------------------------------------------------------------------------------------
def plot_step(result: StepResult, path: str | Path) -> Path:
    """Write a 4-panel figure of a valve step (command/current/spool, pressures, motion, force)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t_ms = result.time_s * 1e3
    fig, ax = plt.subplots(4, 1, figsize=(8, 10), sharex=True)
    ax[0].plot(t_ms, result.valve_v, label="command (V)")
    ax[0].plot(t_ms, result.current_a * 1e3, label="current (mA)")
    ax[0].set_ylabel("V, mA")
    ax0 = ax[0].twinx()
    ax0.plot(t_ms, result.spool_norm, "C2", label="spool")
    ax0.set_ylabel("spool (fraction of full opening)")
    ax0.legend(loc="lower right", fontsize=8)
    ax[1].plot(t_ms, result.p_a_pa / 1e6, label="p_A")
    ax[1].plot(t_ms, result.p_b_pa / 1e6, label="p_B")
    ax[1].set_ylabel("pressure (MPa)")
    ax[2].plot(t_ms, result.true_disp_m * 1e3, label="displacement (true)")
    ax[2].plot(t_ms, result.disp_m * 1e3, ".", ms=1, label="displacement (measured)")
    ax2 = ax[2].twinx()
    ax2.plot(t_ms, result.vel_m_per_s, "C3", lw=0.8, label="velocity")
    ax2.set_ylabel("velocity (m/s)")
    ax[2].set_ylabel("displacement (mm)")
    ax[3].plot(t_ms, result.force_n / 1e3, label="load cell (measured)")
    ax[3].set_ylabel("force (kN)")
    ax[3].set_xlabel("time (ms)")
    for a in ax:
        a.grid(True, alpha=0.3)
        a.legend(loc="best", fontsize=8)
    fig.suptitle(f"valve step {result.volts:g} V  {result.profile}")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_frf(result: FrfResult, path: str | Path) -> Path:
    """Write amplitude ratio, phase and effective delay against frequency."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(3, 1, figsize=(7, 9), sharex=True)
    f = result.freqs_hz
    ax[0].semilogx(f, result.amplitude_ratio, "o-")
    ax[0].set_ylabel("amplitude ratio")
    ax[1].semilogx(f, result.phase_deg, "o-")
    ax[1].set_ylabel("phase (deg)")
    ax[2].semilogx(f, result.delay_phase_s * 1e3, "o-", label="-phase/omega")
    if np.any(np.isfinite(result.delay_xcorr_s)):
        ax[2].semilogx(f, result.delay_xcorr_s * 1e3, "s--", label="cross-correlation")
    ax[2].set_ylabel("effective delay (ms)")
    ax[2].set_xlabel("frequency (Hz)")
    ax[2].legend(fontsize=8)
    for a in ax:
        a.grid(True, which="both", alpha=0.3)
    fig.suptitle(f"P loop Kp = {result.kp_v_per_v:g} V/V at {result.rate_hz:g} Hz, "
                 f"{result.amplitude_m * 1e3:g} mm  {result.profile}")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

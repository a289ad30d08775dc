"""``rths sweep``: identify the closed displacement loop (command -> measured) with a chirp.

Runs an ordinary tracking test whose target is a logarithmic chirp (no compensation, the test's control
law), then estimates the frequency response from the RUNNING part of the telemetry with Welch's
cross-spectral method (H1 estimator, scipy.signal.csd / welch) and reports, per frequency band: amplitude
ratio, phase and effective delay -phase/omega, with the coherence so that a user sees where the estimate
can be trusted. A three-pole model b0/(s^3 + a2 s^2 + a1 s + a0) is fitted to it, ready for the
``model_based`` compensator (Carrion & Spencer), and the mean delay is what a fixed-delay anchor
(polynomial, inverse) should be told.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
from scipy import signal

from controller.runtime.safety import RUNNING, STATE_CODE
from controller.runtime.telemetry import read_telemetry


@dataclasses.dataclass(frozen=True)
class SweepSettings:
    amplitude_m: float = 0.002
    f0_hz: float = 0.2
    f1_hz: float = 20.0
    duration_s: float = 40.0
    taper_s: float = 0.5


def sweep_target(settings: SweepSettings) -> dict[str, Any]:
    return {"kind": "chirp", "amplitude_m": settings.amplitude_m, "f0_hz": settings.f0_hz,
            "f1_hz": settings.f1_hz, "duration_s": settings.duration_s, "method": "log",
            "taper_s": settings.taper_s}


def frequency_response(target_m: np.ndarray, measured_m: np.ndarray, dt_s: float, f0_hz: float,
                       f1_hz: float, *, n_bands: int = 24) -> list[dict[str, float]]:
    """Per log-spaced band in [f0, f1]: amplitude ratio, phase, delay and coherence (H1 estimator)."""
    fs = 1.0 / dt_s
    x = np.asarray(target_m, float) - np.mean(target_m)
    y = np.asarray(measured_m, float) - np.mean(measured_m)
    nper = int(min(len(x), 2 ** math.ceil(math.log2(max(256, 4.0 * fs / max(f0_hz, 0.1))))))
    # Welch drops the samples after the last whole segment: for a chirp that is its highest frequencies.
    # Zero-pad both signals to whole half-segments so every sample is analysed.
    step = nper // 2
    pad = (-(len(x) - nper)) % step if len(x) > nper else 0
    x = np.concatenate([x, np.zeros(pad)])
    y = np.concatenate([y, np.zeros(pad)])
    f, pxy = signal.csd(x, y, fs=fs, nperseg=nper)
    _, pxx = signal.welch(x, fs=fs, nperseg=nper)
    _, coh = signal.coherence(x, y, fs=fs, nperseg=nper)
    h = pxy / np.where(pxx > 0, pxx, np.inf)
    edges = np.geomspace(max(f0_hz, f[1]), f1_hz, n_bands + 1)
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (f >= lo) & (f < hi) & (pxx > 1e-6 * pxx.max())
        if not sel.any():
            continue
        w = pxx[sel]
        hb = np.sum(h[sel] * w) / np.sum(w)  # excitation-weighted mean of the band
        fc = float(np.sum(f[sel] * w) / np.sum(w))
        phase = float(np.angle(hb))
        rows.append({"freq_hz": fc, "amplitude_ratio": float(abs(hb)), "phase_deg": math.degrees(phase),
                     "delay_ms": -phase / (2 * math.pi * fc) * 1e3, "coherence": float(np.mean(coh[sel])),
                     "frf_re": float(hb.real), "frf_im": float(hb.imag)})
    return rows


def analyse(run_dir: Path, settings: SweepSettings, rate_hz: float) -> dict[str, Any]:
    from controller.compensation import fit_three_pole_model
    from controller.reports.metrics import tracking_delay_s

    tel = read_telemetry(run_dir)
    run = tel[tel["state"] == STATE_CODE[RUNNING]]
    if len(run) < 1000:
        raise ValueError(f"the sweep ran only {len(run)} cycles: nothing to analyse")
    dt = 1.0 / rate_hz
    rows = frequency_response(run["target_m"], run["measured_m"], dt, settings.f0_hz, settings.f1_hz)
    good = [r for r in rows if r["coherence"] > 0.9]
    freq = np.array([r["freq_hz"] for r in good])
    frf = np.array([complex(r["frf_re"], r["frf_im"]) for r in good])
    model = fit_three_pole_model(freq, frf) if len(good) >= 4 else None
    delay_s, _ = tracking_delay_s(run["measured_m"], run["target_m"], dt)
    return {"bands": rows, "delay_ms_overall": delay_s * 1e3,
            "delay_ms_mean_0_5_to_5hz": float(np.mean([r["delay_ms"] for r in good if 0.5 <= r["freq_hz"] <= 5.0]))
            if any(0.5 <= r["freq_hz"] <= 5.0 for r in good) else float("nan"),
            "model_based_params": model}


def plot_sweep(result: dict[str, Any], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    rows = result["bands"]
    f = [r["freq_hz"] for r in rows]
    fig = Figure(figsize=(8, 8))
    ax1, ax2, ax3 = fig.subplots(3, 1, sharex=True)
    ax1.semilogx(f, [r["amplitude_ratio"] for r in rows], "o-")
    ax1.axhline(1.0, color="0.6", lw=0.8)
    ax1.set_ylabel("amplitude ratio")
    ax2.semilogx(f, [r["phase_deg"] for r in rows], "o-")
    ax2.set_ylabel("phase (deg)")
    ax3.semilogx(f, [r["delay_ms"] for r in rows], "o-")
    ax3.set_ylabel("delay −φ/ω (ms)")
    ax3.set_xlabel("frequency (Hz)")
    for ax in (ax1, ax2, ax3):
        ax.grid(True, which="both", alpha=0.3)
    if result.get("model_based_params"):
        from controller.compensation.model_based import three_pole_frf

        ff = np.geomspace(min(f), max(f), 200)
        hm = three_pole_frf(result["model_based_params"], ff)
        ax1.semilogx(ff, np.abs(hm), "--", label="3-pole fit")
        ax2.semilogx(ff, np.degrees(np.unwrap(np.angle(hm))), "--")
        ax3.semilogx(ff, -np.unwrap(np.angle(hm)) / (2 * np.pi * ff) * 1e3, "--")
        ax1.legend()
    fig.suptitle("Closed-loop frequency response (command → measured)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return Path(path)

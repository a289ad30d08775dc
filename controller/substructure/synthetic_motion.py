"""Seeded synthetic ground motions: Kanai–Tajimi filtered white noise under an intensity envelope.

The Kanai–Tajimi model (Kanai 1957, Tajimi 1960) takes the ground as a linear SDOF soil layer excited
by white noise at bedrock; the ground acceleration has the one-sided power spectral density

    S(ω) = S0 · (ω_g⁴ + 4ζ_g²ω_g²ω²) / ((ω_g² − ω²)² + 4ζ_g²ω_g²ω²),

i.e. it is the white noise w(t) through H(s) = (2ζ_g ω_g s + ω_g²) / (s² + 2ζ_g ω_g s + ω_g²).
Earthquakes are not stationary, so the filtered noise is multiplied by the Amin–Ang (1968)
envelope: (t/t1)² rising to 1 at ``rise_s``, 1 until ``strong_end_s``, then exp(−c (t − t2)). The
result is scaled to a peak ground acceleration. Defaults are the firm-soil values usually quoted
with the model (ω_g = 5π rad/s, i.e. 2.5 Hz, ζ_g = 0.6).

Pure arithmetic (numpy, scipy.signal for the exact discretization); the seed fixes the record.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import signal

from controller.substructure.ground_motions import G_M_PER_S2, GroundMotion
from rths_common.errors import ConfigError

__all__ = ["KanaiTajimi", "kanai_tajimi_motion", "kanai_tajimi_psd", "amin_ang_envelope"]


@dataclass(frozen=True)
class KanaiTajimi:
    """Parameters of a synthetic record (see the module docstring for the equations)."""

    ground_frequency_hz: float = 2.5     # ω_g / 2π
    ground_damping: float = 0.6          # ζ_g
    duration_s: float = 20.0
    rise_s: float = 2.0                  # t1: end of the (t/t1)² build-up
    strong_end_s: float = 10.0           # t2: end of the strong phase
    decay_per_s: float = 0.3             # c of exp(−c (t − t2))
    pga_g: float = 0.3

    def __post_init__(self) -> None:
        checks = (("ground_frequency_hz", self.ground_frequency_hz > 0), ("ground_damping", self.ground_damping > 0),
                  ("duration_s", self.duration_s > 0), ("rise_s", self.rise_s > 0),
                  ("strong_end_s", self.strong_end_s >= self.rise_s), ("decay_per_s", self.decay_per_s >= 0),
                  ("pga_g", self.pga_g > 0))
        for key, ok in checks:
            if not ok:
                raise ConfigError(f"expected a positive {key} (strong_end_s >= rise_s), got "
                                  f"{getattr(self, key)!r}", key=key, source="Kanai-Tajimi motion")


def kanai_tajimi_psd(freq_hz: np.ndarray, ground_frequency_hz: float, ground_damping: float) -> np.ndarray:
    """|H(iω)|² of the Kanai–Tajimi filter (S(ω)/S0), 1 at ω = 0."""
    w = 2.0 * math.pi * np.asarray(freq_hz, float)
    wg, zg = 2.0 * math.pi * ground_frequency_hz, ground_damping
    num = wg ** 4 + 4.0 * zg ** 2 * wg ** 2 * w ** 2
    return num / ((wg ** 2 - w ** 2) ** 2 + 4.0 * zg ** 2 * wg ** 2 * w ** 2)


def amin_ang_envelope(t_s: np.ndarray, rise_s: float, strong_end_s: float, decay_per_s: float) -> np.ndarray:
    """Amin–Ang intensity envelope: (t/t1)², then 1, then exp(−c (t − t2))."""
    t = np.asarray(t_s, float)
    return np.where(t < rise_s, (t / rise_s) ** 2,
                    np.where(t <= strong_end_s, 1.0, np.exp(-decay_per_s * (t - strong_end_s))))


def kanai_tajimi_motion(seed: int, dt_s: float = 0.005, params: KanaiTajimi = KanaiTajimi()) -> GroundMotion:
    """One seeded synthetic record: white noise (numpy ``default_rng(seed)``) through the Kanai–Tajimi
    filter (bilinear transform with the ground frequency pre-warped), times the envelope, scaled to
    ``pga_g``. The same seed gives the same record on every machine (numpy's PCG64 stream)."""
    if not (math.isfinite(dt_s) and 0 < dt_s <= 0.05):
        raise ConfigError(f"expected 0 < dt_s <= 0.05 s, got {dt_s!r}", key="dt_s", source="Kanai-Tajimi motion")
    n = int(round(params.duration_s / dt_s)) + 1
    rng = np.random.default_rng(int(seed))
    w = rng.standard_normal(n)
    wg, zg = 2.0 * math.pi * params.ground_frequency_hz, params.ground_damping
    # pre-warped bilinear transform: exact phase and gain at the ground frequency
    bz, az = signal.bilinear([2.0 * zg * wg, wg ** 2], [1.0, 2.0 * zg * wg, wg ** 2],
                             fs=_prewarped_fs(params.ground_frequency_hz, dt_s))
    acc = signal.lfilter(bz, az, w) * amin_ang_envelope(np.arange(n) * dt_s, params.rise_s,
                                                         params.strong_end_s, params.decay_per_s)
    acc *= params.pga_g * G_M_PER_S2 / float(np.max(np.abs(acc)))
    return GroundMotion(acc_m_per_s2=acc, dt_s=dt_s, name=f"Kanai-Tajimi seed {int(seed)}",
                        source=f"synthetic: Kanai-Tajimi f_g {params.ground_frequency_hz:g} Hz, "
                               f"zeta_g {params.ground_damping:g}, seed {int(seed)}")


def _prewarped_fs(f_hz: float, dt_s: float) -> float:
    """The sampling rate to give scipy.signal.bilinear so that f_hz maps exactly (frequency pre-warping)."""
    return math.pi * f_hz / math.tan(math.pi * f_hz * dt_s)

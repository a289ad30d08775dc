"""Measurement chains: displacement transducer and load cell, each with amplifier, anti-alias
filter, Gaussian noise and ADC quantization.

Pure numerical cores: no I/O. The random generator is seeded by the caller (``random.Random``: pure
Python, fast for scalars, and the same stream on every platform for a given seed).
"""
from __future__ import annotations

import math
import random
from dataclasses import dataclass

from rig_sim.components._check import validated
from rig_sim.components._lti import second_order_zoh
from rths_common.tomlconfig import param


@dataclass(frozen=True)
class TransducerParams:
    """Displacement measurement chain (TOML table ``[transducer]``).

    Default: a good LVDT + 16-bit chain on ±100 mm (``gain_v_per_m = 100`` → ±10 V), LSB 3.05 µm,
    about 5 µm rms noise (DESIGN.md §4).
    """

    gain_v_per_m: float = param(100.0, unit="V/m", gt=0, le=1.0e6, doc="transducer sensitivity")
    amplifier_gain: float = param(1.0, gt=0, le=1.0e3, doc="conditioning amplifier gain (V/V)")
    amplifier_offset_v: float = param(0.0, unit="V", ge=-10.0, le=10.0,
                                      doc="amplifier output offset (uncalibrated error)")
    filter_cutoff_hz: float = param(1000.0, unit="Hz", gt=0, le=1.0e6, doc="anti-alias filter cutoff")
    filter_order: int = param(1, choices=(1, 2), doc="1 = first-order RC, 2 = Butterworth")
    adc_bits: int = param(16, ge=8, le=32, doc="ADC resolution")
    adc_range_v: float = param(10.0, unit="V", gt=0, le=100.0, doc="ADC input range +/- adc_range_v")
    noise_rms_m: float = param(5.0e-6, unit="m", ge=0, le=0.1,
                               doc="Gaussian noise at the ADC input, referred to displacement")


@dataclass(frozen=True)
class LoadCellParams:
    """Force measurement chain (TOML table ``[load_cell]``).

    Default: a ±50 kN cell at 10 V full scale (2e-4 V/N), 16-bit (LSB 1.5 N), 2 N rms noise.
    """

    gain_v_per_n: float = param(2.0e-4, unit="V/N", gt=0, le=1.0e3, doc="load cell + bridge sensitivity")
    amplifier_gain: float = param(1.0, gt=0, le=1.0e3, doc="conditioning amplifier gain (V/V)")
    amplifier_offset_v: float = param(0.0, unit="V", ge=-10.0, le=10.0,
                                      doc="amplifier output offset (uncalibrated error)")
    filter_cutoff_hz: float = param(1000.0, unit="Hz", gt=0, le=1.0e6, doc="anti-alias filter cutoff")
    filter_order: int = param(1, choices=(1, 2), doc="1 = first-order RC, 2 = Butterworth")
    adc_bits: int = param(16, ge=8, le=32, doc="ADC resolution")
    adc_range_v: float = param(10.0, unit="V", gt=0, le=100.0, doc="ADC input range +/- adc_range_v")
    noise_rms_n: float = param(2.0, unit="N", ge=0, le=1.0e6,
                               doc="Gaussian noise at the ADC input, referred to force")


class SensorChain:
    """Sensor → amplifier → anti-alias filter → noise → ADC → calibrated value.

    Parameters
    ----------
    sensitivity:
        Sensor gain in V per physical unit (V/m or V/N).
    amplifier_gain, amplifier_offset_v:
        Amplifier ``v = G·(s·q) + v_off``.
    filter_cutoff_hz, filter_order:
        Anti-alias filter (first order, or second-order Butterworth), exactly discretized at
        ``dt_s`` with its input held over each step.
    adc_bits, adc_range_v:
        Quantizer with ``LSB = 2·range/2^bits``, clipped to the codes ``[−2^(b−1), 2^(b−1)−1]``.
    noise_rms:
        Noise standard deviation referred to the physical quantity (added in volts before the ADC).
    dt_s:
        Internal step at which :meth:`filter_step` is called.
    seed:
        Seed of this chain's noise stream (any hashable accepted by ``random.Random``).

    Notes
    -----
    Measured value ``q_m = LSB·clip(round((y + n)/LSB)) / (G s)`` with ``y`` the filter output and
    ``n ~ N(0, (G s σ)²)``. The calibration divides by the nominal gain only, so an amplifier offset
    shows as a constant error (as on a real, un-zeroed channel). Std of the error: ``√(σ² + LSB²/12)``
    referred to the quantity (for σ ≫ LSB/2).
    """

    __slots__ = ("dt_s", "_seed", "_rng", "_gain_v", "_offset_v", "_inv_cal", "_order", "_a1",
                 "_phi", "_gamma", "_y", "_yd", "_lsb", "_inv_lsb", "_code_min", "_code_max",
                 "_noise_v", "lsb", "noise_rms")

    def __init__(self, *, sensitivity: float, amplifier_gain: float, amplifier_offset_v: float,
                 filter_cutoff_hz: float, filter_order: int, adc_bits: int, adc_range_v: float,
                 noise_rms: float, dt_s: float, seed: object):
        if not dt_s > 0:
            raise ValueError(f"expected dt_s > 0, got {dt_s!r}")
        self.dt_s = float(dt_s)
        self._seed = seed
        self._rng = random.Random(seed)
        self._gain_v = sensitivity * amplifier_gain
        self._offset_v = amplifier_offset_v
        self._inv_cal = 1.0 / self._gain_v
        self._order = filter_order
        w = 2.0 * math.pi * filter_cutoff_hz
        self._a1 = 1.0 - math.exp(-w * self.dt_s)
        if filter_order == 2:
            self._phi, self._gamma = second_order_zoh(w, math.sqrt(0.5), self.dt_s)
        else:
            self._phi, self._gamma = ((1.0, 0.0), (0.0, 1.0)), (0.0, 0.0)
        self._lsb = 2.0 * adc_range_v / 2.0 ** adc_bits
        self._inv_lsb = 1.0 / self._lsb
        self._code_max = 2 ** (adc_bits - 1) - 1
        self._code_min = -(2 ** (adc_bits - 1))
        self._noise_v = noise_rms * self._gain_v
        self.lsb = self._lsb * self._inv_cal
        self.noise_rms = noise_rms
        self._y = self._offset_v
        self._yd = 0.0

    def reset(self) -> None:
        """Initial rest (filter settled at zero input) and the noise stream restarted."""
        self._rng = random.Random(self._seed)
        self._y = self._offset_v
        self._yd = 0.0

    def filter_step(self, value: float) -> None:
        """Advance the analog filter one step with the physical ``value`` held over the step."""
        u = self._gain_v * value + self._offset_v
        if self._order == 1:
            self._y += (u - self._y) * self._a1
        else:
            (p11, p12), (p21, p22) = self._phi
            g1, g2 = self._gamma
            y, yd = self._y, self._yd
            self._y, self._yd = p11 * y + p12 * yd + g1 * u, p21 * y + p22 * yd + g2 * u

    def filtered(self) -> float:
        """Filter output referred to the physical quantity, before noise and ADC."""
        return self._y * self._inv_cal

    def measure(self) -> float:
        """One ADC conversion now (draws one noise sample); the calibrated measured value."""
        v = self._y
        if self._noise_v > 0.0:
            v += self._rng.gauss(0.0, self._noise_v)
        code = round(v * self._inv_lsb)
        if code > self._code_max:
            code = self._code_max
        elif code < self._code_min:
            code = self._code_min
        return code * self._lsb * self._inv_cal


def displacement_chain(params: TransducerParams, dt_s: float, seed: object) -> SensorChain:
    """The displacement measurement chain of ``[transducer]``."""
    validated(params, TransducerParams, "transducer")
    return _chain(params, params.gain_v_per_m, params.noise_rms_m, dt_s, seed)


def load_cell_chain(params: LoadCellParams, dt_s: float, seed: object) -> SensorChain:
    """The force measurement chain of ``[load_cell]``."""
    validated(params, LoadCellParams, "load_cell")
    return _chain(params, params.gain_v_per_n, params.noise_rms_n, dt_s, seed)


def _chain(params: TransducerParams | LoadCellParams, sensitivity: float, noise_rms: float, dt_s: float,
           seed: object) -> SensorChain:
    """Sensor, amplifier, filter and ADC of either chain (their settings have the same names)."""
    return SensorChain(sensitivity=sensitivity, amplifier_gain=params.amplifier_gain,
                       amplifier_offset_v=params.amplifier_offset_v,
                       filter_cutoff_hz=params.filter_cutoff_hz, filter_order=params.filter_order,
                       adc_bits=params.adc_bits, adc_range_v=params.adc_range_v,
                       noise_rms=noise_rms, dt_s=dt_s, seed=seed)



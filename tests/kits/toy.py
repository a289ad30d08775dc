"""A toy actuator and a synthetic target for validating compensators offline (no bus, no rig).

Used by the unit and contract tests and by ``tools/bench_compensators.py``; not part of the programs
(score runs with ``controller.reports.metrics``: ``nrms_error_pct`` is J2, ``tracking_delay_s`` J1).
The plant is the one of DESIGN §6's feasibility check: a first-order lag (12 ms) followed by a pure
delay (2 ms), at the control sub-step; the target is the displacement of a 1.5 Hz SDOF oscillator under
a synthetic, band-limited, earthquake-like ground acceleration.
"""
from __future__ import annotations

import math
from typing import Protocol

import numpy as np
from scipy import signal


class _Stepper(Protocol):
    def step(self, target_m: float, measured_m: float) -> float: ...


class ToyActuator:
    """x(n+1) = a·x(n) + (1−a)·u(n − d), a = exp(−dt/τ); measured = x + Gaussian noise.

    The effective delay of this plant at low frequency is τ + d·dt (12 + 2 = 14 ms by default).
    ``lag_s`` may be changed during a run (plant change test) with :meth:`set_lag`.
    """

    def __init__(self, dt_s: float, lag_s: float = 0.012, delay_s: float = 0.002,
                 noise_m: float = 0.0, seed: int = 0) -> None:
        self.dt_s = dt_s
        self.delay_steps = int(round(delay_s / dt_s))
        self.noise_m = noise_m
        self.seed = seed
        self.set_lag(lag_s)
        self.reset()

    def set_lag(self, lag_s: float) -> None:
        self.lag_s = lag_s
        self._a = math.exp(-self.dt_s / lag_s)

    def reset(self) -> None:
        self.x_m = 0.0
        self._queue = np.zeros(self.delay_steps + 1)
        self._qpos = 0
        self._rng = np.random.default_rng(self.seed)

    def measure(self) -> float:
        if self.noise_m > 0.0:
            return self.x_m + self.noise_m * float(self._rng.standard_normal())
        return self.x_m

    def advance(self, command_m: float) -> None:
        q = self._queue
        q[self._qpos] = command_m
        self._qpos = (self._qpos + 1) % q.size
        delayed = q[self._qpos]  # the command from delay_steps sub-steps ago
        self.x_m = self._a * self.x_m + (1.0 - self._a) * delayed


def earthquake_like_target(dt_s: float = 1e-3, duration_s: float = 20.0, f_hz: float = 1.5,
                           zeta: float = 0.05, peak_m: float = 0.02, seed: int = 0) -> np.ndarray:
    """Displacement of an SDOF oscillator (f_hz, zeta) under band-limited (0.3–8 Hz) enveloped noise.

    The envelope rises over 2 s, is strong until 8 s and decays exponentially (time constant 4 s),
    like a far-field record; the response is scaled to ``peak_m`` and starts from rest.
    """
    rng = np.random.default_rng(seed)
    n = int(round(duration_s / dt_s))
    t = np.arange(n) * dt_s
    sos = signal.butter(4, [0.3, 8.0], btype="bandpass", fs=1.0 / dt_s, output="sos")
    ag = signal.sosfilt(sos, rng.standard_normal(n))
    env = np.where(t < 2.0, (t / 2.0) ** 2, np.where(t < 8.0, 1.0, np.exp(-(t - 8.0) / 4.0)))
    ag *= env
    wn = 2.0 * math.pi * f_hz
    sys = signal.StateSpace([[0.0, 1.0], [-wn * wn, -2.0 * zeta * wn]], [[0.0], [-1.0]],
                            [[1.0, 0.0]], [[0.0]])
    dsys = sys.to_discrete(dt_s, method="zoh")
    x = np.zeros(2)
    out = np.empty(n)
    ad, bd = dsys.A, dsys.B[:, 0]
    for i in range(n):
        out[i] = x[0]
        x = ad @ x + bd * ag[i]
    return out * (peak_m / np.max(np.abs(out)))


def simulate(comp: _Stepper, target_m: np.ndarray, plant: ToyActuator,
             lag_change: tuple[int, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Run ``comp`` in closed loop with ``plant``; returns (command, true plant displacement).

    Each sub-step: measure → ``comp.step(target, measured)`` → plant advances with the command.
    ``lag_change=(index, lag_s)`` changes the plant lag at that sample.
    """
    n = target_m.size
    cmd = np.empty(n)
    pos = np.empty(n)
    for i in range(n):
        if lag_change is not None and i == lag_change[0]:
            plant.set_lag(lag_change[1])
        pos[i] = plant.x_m
        u = comp.step(float(target_m[i]), plant.measure())
        cmd[i] = u
        plant.advance(u)
    return cmd, pos

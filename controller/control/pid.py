"""Discrete PID displacement controller (the inner loop): error in transducer volts, output in valve volts.

Units convention (the lab convention, see ``docs/control.md``): the controller works on the
displacement *as the transducer reports it*, in volts, ``x_v = G_x · x_m`` with the transducer gain
``G_x`` [V/m] given at construction (default 100 V/m). Gains are therefore those a lab quotes for its
servo controller: ``kp`` in V/V (``Kp = 8 V/V`` at 100 V/m is 800 V of valve command per metre of
error), ``ki`` in 1/s (V of valve per V·s of error), ``kd`` in s (V of valve per V/s of measured rate).

Pure numerical core: no I/O, no clocks, no logging. O(1) per step, floats only.
"""
from __future__ import annotations

import math

from rths_common.errors import ConfigError

#: Anti-windup strategies accepted by :class:`PID`.
ANTI_WINDUP = ("clamp", "back_calculation", "none")


def _check(name: str, value: float, *, gt: float | None = None, ge: float | None = None,
           le: float | None = None, unit: str = "") -> float:
    value = float(value)
    ok = math.isfinite(value)
    rule = ""
    if gt is not None:
        ok = ok and value > gt
        rule = f"> {gt:g}"
    if ge is not None:
        ok = ok and value >= ge
        rule = f">= {ge:g}"
    if le is not None:
        ok = ok and value <= le
        rule = f"{rule} and <= {le:g}" if rule else f"<= {le:g}"
    if not ok:
        raise ConfigError(f"expected {name} {rule}{' ' + unit if unit else ''}, got {value!r}", key=name)
    return value


class PID:
    """Discrete PID with derivative on measurement, derivative filter, output limit and anti-windup.

    Parameters
    ----------
    dt_s:
        Controller period T [s]; fixed for the life of the object.
    kp_v_per_v:
        Proportional gain K_p [V valve / V transducer].
    ki_per_s:
        Integral gain K_i [V valve / (V transducer · s)] (parallel form; ``T_i = K_p / K_i``).
    kd_s:
        Derivative gain K_d [V valve / (V transducer / s)] (parallel form; ``T_d = K_d / K_p``).
    derivative_filter_s:
        Time constant T_f [s] of the first-order filter on the derivative; 0 = raw backward difference.
    output_limit_v:
        Symmetric valve-command limit u_max [V], in (0, 10].
    transducer_gain_v_per_m:
        G_x [V/m]: converts the setpoint and the measurement from metres to transducer volts.
    anti_windup:
        ``"clamp"`` (conditional integration, default), ``"back_calculation"`` or ``"none"``.
    tracking_time_s:
        Back-calculation tracking time T_t [s] (>= dt_s). Default: ``sqrt(T_i T_d)`` if there is
        derivative action, else ``T_i`` (Åström & Hägglund's rule), never below dt_s.

    Notes
    -----
    With ``e = G_x (r − y)`` and ``y_v = G_x y`` (r setpoint, y measurement, both in m), step k computes
    (Åström & Hägglund, *Advanced PID Control*, ISA 2006, §3.5 and §13; Åström & Murray,
    *Feedback Systems*, §10.5)::

        P(k) = K_p e(k)
        D(k) = a D(k−1) − b (y_v(k) − y_v(k−1)),   a = T_f/(T_f+T),  b = K_d/(T_f+T)
        v(k) = P(k) + I(k) + D(k) + u_ff(k)                  (unsaturated)
        u(k) = sat(v(k), ±u_max)
        I(k+1) = I(k) + T K_i e(k)                          ("none")
               = same, skipped if v > u_max and e > 0, or v < −u_max and e < 0      ("clamp")
               = I(k) + T (K_i e(k) + (u(k) − v(k)) / T_t)  ("back_calculation")

    The derivative is the backward-Euler discretization of ``−K_d s/(T_f s + 1) · y_v``: it acts on the
    measurement only (no kick on setpoint steps), a step of Δ in y gives a first value
    ``−b Δ`` that decays by ``a`` per sample, with total area ``−K_d Δ`` (exactly the ideal
    derivative's). The integral uses the forward rectangle rule, so the output at step k never depends
    on the anti-windup decision taken at step k. ``u_ff`` is an optional additive feedforward (the
    MCS part of the composed law): saturation and anti-windup act on the *total* command, so the
    integrator does not wind up when another part of the law saturates the valve.

    The first step after construction or :meth:`reset` has no derivative contribution (there is no
    previous measurement to difference; using zero would kick the valve by the initial position).
    """

    def __init__(self, dt_s: float, *, kp_v_per_v: float, ki_per_s: float = 0.0, kd_s: float = 0.0,
                 derivative_filter_s: float = 0.0, output_limit_v: float = 10.0,
                 transducer_gain_v_per_m: float = 100.0, anti_windup: str = "clamp",
                 tracking_time_s: float | None = None):
        self.dt_s = _check("dt_s", dt_s, gt=0.0, unit="s")
        self.kp_v_per_v = _check("kp_v_per_v", kp_v_per_v, ge=0.0, unit="V/V")
        self.ki_per_s = _check("ki_per_s", ki_per_s, ge=0.0, unit="1/s")
        self.kd_s = _check("kd_s", kd_s, ge=0.0, unit="s")
        self.derivative_filter_s = _check("derivative_filter_s", derivative_filter_s, ge=0.0, unit="s")
        self.output_limit_v = _check("output_limit_v", output_limit_v, gt=0.0, le=10.0, unit="V")
        self.transducer_gain_v_per_m = _check("transducer_gain_v_per_m", transducer_gain_v_per_m,
                                              gt=0.0, unit="V/m")
        if anti_windup not in ANTI_WINDUP:
            raise ConfigError(f"expected one of {', '.join(map(repr, ANTI_WINDUP))}, got {anti_windup!r}",
                              key="anti_windup")
        self.anti_windup = anti_windup
        if tracking_time_s is None:
            tracking_time_s = self._default_tracking_time_s()
        self.tracking_time_s = _check("tracking_time_s", tracking_time_s, ge=self.dt_s, unit="s")
        tf = self.derivative_filter_s
        self._a_d = tf / (tf + self.dt_s)
        self._b_d = self.kd_s / (tf + self.dt_s)
        self._lim = self.output_limit_v
        self._g = self.transducer_gain_v_per_m
        self.reset()

    def _default_tracking_time_s(self) -> float:
        if self.ki_per_s == 0.0:
            return max(1.0, self.dt_s)  # unused: no integral action
        if self.kp_v_per_v == 0.0:
            ti = 1.0 / self.ki_per_s
        else:
            ti = self.kp_v_per_v / self.ki_per_s
        tt = math.sqrt(ti * self.kd_s / self.kp_v_per_v) if self.kd_s > 0 and self.kp_v_per_v > 0 else ti
        return min(max(tt, self.dt_s), 1e6)  # 1e6 s: no tracking in practice (tiny K_i)

    def reset(self) -> None:
        """Return to initial rest: integral and derivative states zero, no previous measurement."""
        self.integral_v = 0.0
        self.derivative_v = 0.0
        self._y_prev_v = 0.0
        self._primed = False
        #: Unsaturated PID contribution of the last step (P + I + D, without feedforward) [V].
        self.u_pid_v = 0.0
        #: Unsaturated total of the last step (PID + feedforward) [V].
        self.unsaturated_v = 0.0
        #: Sign of the last step's saturation: +1 high, −1 low, 0 inside the limits.
        self.saturation_sign = 0

    def step(self, setpoint_m: float, measured_m: float, feedforward_v: float = 0.0) -> float:
        """One controller period: return the saturated valve command [V].

        Parameters
        ----------
        setpoint_m, measured_m:
            Demanded and measured displacement [m].
        feedforward_v:
            Additive command from another part of the law [V], inside the same saturation.
        """
        g = self._g
        e = g * (setpoint_m - measured_m)
        y = g * measured_m
        if self._primed:
            self.derivative_v = self._a_d * self.derivative_v - self._b_d * (y - self._y_prev_v)
        else:
            self._primed = True
        self._y_prev_v = y
        u_pid = self.kp_v_per_v * e + self.integral_v + self.derivative_v
        v = u_pid + feedforward_v
        lim = self._lim
        if v > lim:
            u, sat = lim, 1
        elif v < -lim:
            u, sat = -lim, -1
        else:
            u, sat = v, 0
        mode = self.anti_windup
        if self.ki_per_s == 0.0:
            pass  # no integral action: the integral stays at rest whatever the mode
        elif mode == "clamp":
            if not (sat * e > 0.0):
                self.integral_v += self.dt_s * self.ki_per_s * e
        elif mode == "back_calculation":
            self.integral_v += self.dt_s * (self.ki_per_s * e + (u - v) / self.tracking_time_s)
        else:
            self.integral_v += self.dt_s * self.ki_per_s * e
        self.u_pid_v = u_pid
        self.unsaturated_v = v
        self.saturation_sign = sat
        return u

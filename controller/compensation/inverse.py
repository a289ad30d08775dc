"""Chen & Ricles inverse compensation, fixed and adaptive (tracking-indicator) forms."""
from __future__ import annotations

import dataclasses
import math

from controller.compensation.base import Compensator, _InputGuard, finite_or
from rths_common.errors import ConfigError
from rths_common.tomlconfig import param


@dataclasses.dataclass(frozen=True)
class InverseParams:
    delay_s: float = param(0.014, unit="s", ge=0.0, le=0.2,
                           doc="actuator delay tau; alpha = tau/dt (alpha < 1 is clamped to 1)")


class InverseCompensation(Compensator):
    """Inverse compensation with a fixed delay (Chen & Ricles 2009).

    Notes
    -----
    The actuator is modelled as reaching its command linearly over α = τ/Δt steps,
    α x_m(i) − (α−1) x_m(i−1) = x_c(i), i.e. G_a(z) = z/(αz − (α−1)). The compensator is its inverse

        x_c(i) = α x_t(i) − (α−1) x_t(i−1)   ≈ x_t + (α−1)Δt ẋ_t  (a phase lead).

    α is clamped to ≥ 1 (α = 1 is no compensation).
    """

    name = "inverse"
    Params = InverseParams
    DIAGNOSTIC_KEYS = ("delta_u_m", "healthy", "alpha")

    def __init__(self, dt_s: float, **params: object) -> None:
        super().__init__(dt_s, **params)
        self._alpha0 = max(1.0, self.params.delay_s / self.dt_s)
        self._guard = _InputGuard()
        self.reset()

    def reset(self) -> None:
        self._guard.reset()
        self._prev_target_m = 0.0
        self._alpha = self._alpha0
        self._du = 0.0

    def step(self, target_m: float, measured_m: float) -> float:
        return self._command(self._guard.target(target_m))

    def _command(self, u_c: float) -> float:
        """x_c(i) = α x_t(i) − (α−1) x_t(i−1) with the current α (the target if that is not finite)."""
        a = self._alpha
        out = finite_or(a * u_c - (a - 1.0) * self._prev_target_m, u_c)
        self._prev_target_m = u_c
        self._du = out - u_c
        return out

    def diagnostics(self) -> dict[str, float]:
        return {"delta_u_m": self._du, "healthy": 1.0, "alpha": self._alpha}


@dataclasses.dataclass(frozen=True)
class AdaptiveInverseParams:
    delay_s: float = param(0.010, unit="s", ge=0.0, le=0.2,
                           doc="initial delay estimate alpha_est*dt")
    kp_per_m2: float = param(1.0e5, unit="1/m^2", ge=0.0,
                             doc="gain on the tracking indicator TI (alpha steps per m^2)")
    ki_per_m2_s: float = param(0.0, unit="1/(m^2 s)", ge=0.0,
                               doc="gain on the time integral of TI")
    delay_max_s: float = param(0.08, unit="s", gt=0.0, le=0.5,
                               doc="upper bound of the adapted delay alpha*dt")

    def validate(self) -> None:
        if self.delay_s > self.delay_max_s:
            raise ConfigError(f"expected delay_s <= delay_max_s = {self.delay_max_s:g} s, "
                              f"got {self.delay_s:g}", key="delay_s")


class AdaptiveInverseCompensation(InverseCompensation):
    """Adaptive inverse compensation with the tracking indicator (Chen, Ricles et al. 2010).

    Notes
    -----
    α(i) = α_est + k_p TI(i) + k_i Σ TI Δt, clamped to [1, delay_max_s/Δt], used in
    x_c(i) = α(i) x_t(i) − (α(i)−1) x_t(i−1). The tracking indicator (Mercan & Ricles) is half the
    area enclosed by the measured-vs-target hysteresis so far, computed by the trapezoidal rule:

        A(i)  = A(i−1)  + ½(x_t(i)+x_t(i−1))(x_m(i)−x_m(i−1))
        TA(i) = TA(i−1) + ½(x_m(i)+x_m(i−1))(x_t(i)−x_t(i−1))
        TI(i) = ½(A(i) − TA(i))

    With this ordering TI grows when x_m lags x_t: for x_t = sin ωt, x_m = sin(ωt − φ),
    d(A − TA)/dt = x_t ẋ_m − x_m ẋ_t = ω sin φ > 0. (The literature notes recall A with x_m and TA
    with x_t, which gives the opposite sign; we keep "TI > 0 means lag", docs/compensators.md.)
    A missing (non-finite) measurement freezes TI for that sample.
    """

    name = "adaptive_inverse"
    Params = AdaptiveInverseParams
    DIAGNOSTIC_KEYS = ("delta_u_m", "healthy", "alpha", "tracking_indicator_m2", "est_delay_s")

    def __init__(self, dt_s: float, **params: object) -> None:
        Compensator.__init__(self, dt_s, **params)
        p = self.params
        self._alpha0 = max(1.0, p.delay_s / self.dt_s)
        self._alpha_max = max(1.0, p.delay_max_s / self.dt_s)
        self._guard = _InputGuard()
        self.reset()

    def reset(self) -> None:
        super().reset()
        self._prev_measured_m = 0.0
        self._ti_m2 = 0.0
        self._ti_int_m2_s = 0.0

    def step(self, target_m: float, measured_m: float) -> float:
        u_c = self._guard.target(target_m)
        u_m, valid = self._guard.measured(measured_m)
        p = self.params
        if valid:
            x_t0, x_m0 = self._prev_target_m, self._prev_measured_m
            d_ti = 0.25 * ((u_c + x_t0) * (u_m - x_m0) - (u_m + x_m0) * (u_c - x_t0))
            if math.isfinite(d_ti):
                self._ti_m2 += d_ti
                self._ti_int_m2_s += self._ti_m2 * self.dt_s
            self._prev_measured_m = u_m
        alpha = self._alpha0 + p.kp_per_m2 * self._ti_m2 + p.ki_per_m2_s * self._ti_int_m2_s
        if not math.isfinite(alpha):
            alpha = self._alpha0
        self._alpha = min(max(alpha, 1.0), self._alpha_max)
        return self._command(u_c)

    def diagnostics(self) -> dict[str, float]:
        return {"delta_u_m": self._du, "healthy": 1.0, "alpha": self._alpha,
                "tracking_indicator_m2": self._ti_m2, "est_delay_s": self._alpha * self.dt_s}

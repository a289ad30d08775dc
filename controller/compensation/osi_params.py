"""The parameters of the OSI compensator (:mod:`controller.compensation.osi`) and its velocity filters.

Each parameter's doc is what ``rths compare``, the report's "What differs between the cases" table and
docs/osi.md show; the equations that use them are in the compensator's docstring.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy import signal

from rths_common.tomlconfig import param

__all__ = ["OsiParams", "butter2_lowpass_sos", "velocity_notch_sos"]


@dataclasses.dataclass(frozen=True)
class OsiParams:
    k_lag: int = param(2, ge=1, le=1000,
                       doc="update interval K in sub-steps: theta is updated every K sub-steps and the "
                           "regressor lags are K apart (seed Eqs. 4, 6). The seed's Eq. 3 (K*dt >= the "
                           "largest lag) is met by the identification delay D instead (id_delay, lag_s), "
                           "so K can be short: OSI then predicts K + lag ahead, not 2 x lag (docs/osi.md)")
    lag_s: float = param(0.015, unit="s", gt=0.0, le=1.0,
                         doc="largest actuator lag delta_t of seed Eq. 3; the identification delay is "
                             "D = ceil(lag_s/dt) sub-steps unless id_delay is given. Default: the default "
                             "rig's 14.5 ms at Kp 8; rths compare sets it from its sweep")
    id_delay: int = param(0, ge=0, le=1000,
                          doc="identification delay D in sub-steps (0 = ceil(lag_s/dt)): the regression "
                              "target is y = delta_u(n-D) + e(n), paired with phi(n-D). Seed Eq. 3's rule, "
                              "D*dt >= the actuator lag, applies to D; id_delay = k_lag is the seed's "
                              "reading (the target waits K sub-steps; docs/osi.md)")
    initial_lead: bool = param(True, doc="start from the lead the lag asks for instead of the seed's "
                                          "theta(0) = 0: b_i(0) = D/(K*n_u) on every velocity regressor, i.e. "
                                          "delta_u = D*dt*(mean velocity of the regressor), as ATS starts from "
                                          "a1 = its delay; also where identification restarts after a fallback "
                                          "(docs/benchmarks.md 'Why the default loses on the demo test')")
    n_u: int = param(6, ge=1, le=20, doc="model order n_u: 3*n_u parameters (seed Eqs. 6-7)")
    forgetting_factor: float = param(0.98, gt=0.0, le=1.0,
                                     doc="RLS forgetting factor lambda per update (seed: 0.96-0.99); "
                                         "'lambda' is accepted as an alias")
    p0: float = param(1.0e4, gt=0.0, le=1.0e12,
                      doc="initial covariance of the velocity group, in scaled regressor units: P(0) "
                          "is diagonal, p0 on the v group and p0*p0_ar_ratio on the -delta_u and e "
                          "groups")
    p0_ar_ratio: float = param(1.0e-6, gt=0.0, le=1.0,
                               doc="initial covariance of the -delta_u and e groups relative to p0 "
                                   "(the v group gets p0): the model starts as a velocity predictor "
                                   "and grows its ARMAX part from data")
    du_vel_factor: float = param(2.0, gt=0.0,
                                 doc="bound |delta_u| <= du_vel_factor*max(K, D)*dt*peak|v| (peak with "
                                     "1 s decay): twice the lead a lag of max(K, D)*dt needs")
    disp_scale_m: float = param(1.0e-3, unit="m", gt=0.0,
                                doc="regressor scaling unit: delta_u, K*dt*v and e are stored in "
                                    "units of disp_scale_m (all three groups are displacements)")
    normalize: bool = param(True, doc="normalized RLS: each equation (phi, y) is divided by "
                                      "s = sqrt(|velocity group of phi|^2 + norm_floor_m^2), so P does "
                                      "not wind up as the amplitude decays; False: the plain RLS of the "
                                      "seed")
    norm_floor_m: float = param(1.0e-4, unit="m", gt=0.0,
                                doc="floor of the normalization s (see normalize), in m before scaling")
    trace_max: float = param(20.0, gt=0.0,
                             doc="covariance trace limit (regressor units), a ratchet: trace(P) "
                                 "may never rise above max(trace_max, the lowest trace reached so "
                                 "far); P is scaled down when it would")
    gate_vel_m_per_s: float = param(1.0e-3, unit="m/s", ge=0.0,
                                    doc="excitation gate: no update while max |v| in the regressor is "
                                        "below this")
    gate_disp_m: float = param(2.54e-4, unit="m", ge=0.0,
                               doc="excitation gate: no update while the target peak (1 s decay) is "
                                   "below this (ATS's 0.01 in)")
    du_max_m: float = param(0.05, unit="m", gt=0.0,
                            doc="absolute bound on |delta_u| (the relative bound du_vel_factor "
                                "usually binds first)")
    theta_max: float = param(1.0e3, gt=0.0,
                             doc="health: max |theta_i| (scaled units) before fallback")
    health_ratio: float = param(1.2, gt=0.0,
                                doc="health: fall back when rms(e) > health_ratio * rms(max(K, D)*dt*v) "
                                    "+ health_floor_m (max(K, D)*dt*v estimates the uncompensated error "
                                    "of a lag that long)")
    health_floor_m: float = param(5.0e-5, unit="m", ge=0.0,
                                  doc="health: error floor (noise) added to the threshold")
    health_window_s: float = param(0.5, unit="s", gt=0.0,
                                   doc="health: time constant of the running mean squares, and the "
                                       "grace period after (re-)engaging")
    fallback_ramp_s: float = param(0.1, unit="s", gt=0.0,
                                   doc="ramp time of the compensation gain (1 -> 0 on fallback, "
                                       "0 -> 1 on re-engage)")
    reengage_s: float = param(1.0, unit="s", gt=0.0,
                              doc="time in fallback before identification restarts from theta = 0")
    velocity_filter_hz: float = param(0.0, unit="Hz", ge=0.0, le=500.0,
                                      doc="2nd-order Butterworth low-pass on the target velocity v "
                                          "before it enters the regressor (0 = off, the seed's method). "
                                          "For hybrid tests on a rig with a lightly damped hydraulic "
                                          "mode (default rig: ~94 Hz, fed back into the target through "
                                          "the specimen force) 20-40 Hz stops b*omega amplifying it; "
                                          "it costs lag elsewhere (docs/osi.md)")
    velocity_notch_hz: float = param(0.0, unit="Hz", ge=0.0, le=500.0,
                                     doc="notch on the target velocity v before it enters the regressor "
                                         "(0 = off): centred on a rig's lightly damped hydraulic mode it "
                                         "breaks the loop through the specimen force with far less "
                                         "low-frequency lag than velocity_filter_hz")
    velocity_notch_q: float = param(1.0, gt=0.0, le=100.0, doc="quality factor of the velocity notch")
    stale_cycles_passed: int = param(2, ge=0, le=1000,
                                     doc="cycles in a row without a new feedback frame (real time) whose "
                                         "repeated measurement is still used as it is; from the next one "
                                         "on it is missing (e held, no identification from windows that "
                                         "contain it). Feedback 1-2 cycles late is a lag the loop really "
                                         "has; a longer run is an outage that would teach a false lag "
                                         "(0: every repeated sample is missing; docs/osi.md)")
    max_reengage: int = param(3, ge=0, le=1000,
                              doc="re-engagements allowed after fallbacks; after that the "
                                  "compensator stays uncompensated (healthy = 0)")


def butter2_lowpass_sos(cutoff_hz: float, dt_s: float) -> np.ndarray:
    """One SOS row of a 2nd-order Butterworth low-pass (bilinear transform, pre-warped cutoff)."""
    k = math.tan(math.pi * cutoff_hz * dt_s)
    q = math.sqrt(2.0)
    norm = 1.0 / (1.0 + q * k + k * k)
    b0 = k * k * norm
    return np.array([[b0, 2.0 * b0, b0, 1.0, 2.0 * (k * k - 1.0) * norm, (1.0 - q * k + k * k) * norm]])


def velocity_notch_sos(notch_hz: float, q: float, dt_s: float) -> np.ndarray:
    """One SOS row of a 2nd-order IIR notch (scipy.signal.iirnotch): unit gain at DC, zero at notch_hz."""
    b, a = signal.iirnotch(notch_hz, q, fs=1.0 / dt_s)
    return signal.tf2sos(b, a)

"""The seeded Kanai–Tajimi generator: reproducible, scaled, enveloped, and with the model's spectrum."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from controller.substructure.ground_motions import G_M_PER_S2
from controller.substructure.synthetic_motion import (
    KanaiTajimi,
    amin_ang_envelope,
    kanai_tajimi_motion,
    kanai_tajimi_psd,
)
from rths_common.errors import ConfigError


def test_a_seed_fixes_the_record_and_another_seed_changes_it():
    a, b, c = (kanai_tajimi_motion(s) for s in (1, 1, 2))
    assert np.array_equal(a.acc_m_per_s2, b.acc_m_per_s2)
    assert not np.allclose(a.acc_m_per_s2, c.acc_m_per_s2)
    assert a.dt_s == 0.005 and a.n_points == 4001


def test_peak_ground_acceleration_is_the_one_asked_for():
    m = kanai_tajimi_motion(3, params=KanaiTajimi(pga_g=0.45))
    assert np.max(np.abs(m.acc_m_per_s2)) == pytest.approx(0.45 * G_M_PER_S2, rel=1e-12)


def test_the_envelope_builds_up_holds_and_decays():
    p = KanaiTajimi()
    env = amin_ang_envelope(np.array([0.0, 1.0, 2.0, 6.0, 10.0, 20.0]), p.rise_s, p.strong_end_s, p.decay_per_s)
    assert env == pytest.approx([0.0, 0.25, 1.0, 1.0, 1.0, np.exp(-3.0)], rel=1e-12)
    # and the record follows it: rms over 0-0.5 s and 17-20 s well below the strong phase's
    rms = [np.sqrt(np.mean(kanai_tajimi_motion(s).acc_m_per_s2[sl] ** 2))
           for s in range(4) for sl in (slice(0, 100), slice(800, 2000), slice(3400, 4001))]
    rms = np.array(rms).reshape(4, 3)
    assert np.all(rms[:, 0] < 0.1 * rms[:, 1]) and np.all(rms[:, 2] < 0.3 * rms[:, 1])


def test_the_stationary_spectrum_is_kanai_tajimis():
    # a long stationary record (envelope 1 almost everywhere): Welch's estimate against |H|^2 in 1 Hz
    # bands from 0.5 to 15 Hz. ~460 averaged segments: a band's relative standard error is < 3 %,
    # so 12 % is a 4-sigma bound; a filter off by 20 % in frequency or damping is outside it.
    p = KanaiTajimi(duration_s=1200.0, rise_s=0.01, strong_end_s=1200.0, ground_frequency_hz=2.5)
    dt = 0.005
    acc = kanai_tajimi_motion(7, dt, p).acc_m_per_s2
    f, pxx = signal.welch(acc, fs=1.0 / dt, nperseg=1024)
    model = kanai_tajimi_psd(f, p.ground_frequency_hz, p.ground_damping)
    sel = (f > 0.3) & (f < 15.0)
    scale = np.sum(pxx[sel]) / np.sum(model[sel])
    edges = np.arange(0.5, 15.5, 1.0)
    for lo, hi in zip(edges[:-1], edges[1:]):
        band = (f >= lo) & (f < hi)
        ratio = np.sum(pxx[band]) / (scale * np.sum(model[band]))
        assert ratio == pytest.approx(1.0, abs=0.12), f"{lo:g}-{hi:g} Hz"


def test_bad_parameters_are_refused_by_name():
    with pytest.raises(ConfigError, match="ground_damping"):
        KanaiTajimi(ground_damping=0.0)
    with pytest.raises(ConfigError, match="dt_s"):
        kanai_tajimi_motion(0, dt_s=0.0)

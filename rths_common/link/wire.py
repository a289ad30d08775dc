"""CAN wire time and bus load (classical CAN, standard 11-bit identifiers).

Worst-case bit count of a data frame with ``n`` bytes, stuff bits included, plus the 3-bit interframe
space (Davis et al., "Controller Area Network (CAN) schedulability analysis", Real-Time Systems 2007):

    bits(n) = 8 n + 47 + floor((34 + 8 n - 1) / 4)      ->  135 bits for n = 8

At 1 Mbit/s an 8-byte frame occupies 135 us, so the bus carries at most ~7,400 such frames per second.
"""
from __future__ import annotations


def frame_bits(dlc: int) -> int:
    """Worst-case length on the wire of a standard-ID data frame of ``dlc`` bytes (incl. IFS)."""
    n = max(0, min(8, int(dlc)))
    return 8 * n + 47 + (34 + 8 * n - 1) // 4


def frame_time_s(dlc: int, bitrate_bit_per_s: float) -> float:
    return frame_bits(dlc) / float(bitrate_bit_per_s)


def bus_load(frames_per_s: float, bitrate_bit_per_s: float, dlc: int = 8) -> float:
    """Fraction of the bus used by ``frames_per_s`` frames of ``dlc`` bytes (1.0 = saturated)."""
    return frames_per_s * frame_bits(dlc) / float(bitrate_bit_per_s)


def protocol_frames_per_s(rate_hz: float, hydraulics_every: int = 10, status_hz: float = 10.0) -> float:
    """Frames per second of this protocol at a controller rate: command + feedback every cycle,
    hydraulics every ``hydraulics_every`` cycles, status at ``status_hz``."""
    return 2.0 * rate_hz + rate_hz / hydraulics_every + status_hz

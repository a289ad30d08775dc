"""What a controller-side ``Link`` sees of each rig fault injected into the in-process ``rigsim`` node
(lockstep clock): lost frames, latency, repeats, CRC errors, stuck and noisy sensors, supply loss, and
bit reproducibility (split from test_rig_node.py, whose harnesses test the node's own logic)."""
from __future__ import annotations

import math
import statistics
import time

import can
import pytest

from rig_sim import node as rn
from tests.kits.wire_session import Peer
from tests.unit.test_rig_node import CFG, MS, NOISE_M


# ------------------------------------------------------------------ faults as a controller sees them (rigsim)
def _rigsim(faults=(), seed=0, n=1000, volts=None):
    """Drive the in-process rig for n commands at 1 kHz; return the controller Link and the frames."""
    bus = can.Bus(interface="rigsim", channel="default", seed=seed, faults=list(faults))
    peer = Peer()
    link = peer.link
    frames = []  # (command index when received, Received, payload)
    try:
        bus.node.poll(0.0)  # the rig's first RIG_Session (the challenge), without a command (rig time 0)
        peer.see(iter(lambda: bus.recv(timeout=0.01), None))
        for req in (rn.REQ_ARM, rn.REQ_RUN):
            bus.send(peer.control(req))
        for k in range(n):
            v = volts(k) if volts else 0.0
            bus.send(peer.command(v))
            while (msg := bus.recv(timeout=0.01)) is not None:
                frames.append((k, link.classify(msg, k * MS), bytes(msg.data)))
    finally:
        bus.shutdown()
    return link, frames, bus.node.report


def _sine(k):
    return 1.0 * math.sin(2 * math.pi * 5.0 * k * 1e-3)


def test_rigsim_recv_never_waits():
    bus = can.Bus(interface="rigsim", channel="default")
    try:
        t0 = time.perf_counter()
        assert bus.recv(timeout=1.0) is None
        assert time.perf_counter() - t0 < 0.5  # far below the 1 s timeout it was given
    finally:
        bus.shutdown()


def test_drop_shows_as_lost_frames():
    link, frames, rep = _rigsim(["drop:rate=0.2,at=0.1,duration=0.5"], seed=1)
    dropped = rep.faults_injected["drop"]
    assert dropped == pytest.approx(0.2 * 500, abs=5 * math.sqrt(500 * 0.2 * 0.8))  # binomial, 5 sigma
    # fewer than 16 in a row are dropped at this rate, so the 4-bit counter accounts for every one
    assert link.stats.lost_frames == dropped
    assert link.stats.per_message["RIG_Feedback"]["counter_jump"] > 0
    assert link.stats.per_message["RIG_Feedback"]["valid"] + link.stats.per_message["RIG_Feedback"][
        "counter_jump"] == 1000 - dropped


def test_delay_shows_as_latency():
    _, frames, _ = _rigsim(["delay:delay=0.004,at=0.2,duration=0.3"])
    lat = []
    for k, rx, _ in frames:
        if rx.name == "RIG_Feedback" and rx.usable:
            sent = next(j for j in range(k, -1, -1) if j % 16 == int(rx.values["command_counter_echo"]))
            lat.append((k, k - sent))
    before = {d for k, d in lat if k < 190}
    during = {d for k, d in lat if 210 <= k < 490}
    assert before == {0} and during == {4}  # 4 ms at 1 kHz, in rig time


@pytest.mark.parametrize("fault", ["delay:delay=0.005,at=0.2,duration=0.1", "delay:delay=0.005,rate=0.3"])
def test_delay_never_reorders_the_feedback(fault):
    """A CAN node sends one ID's frames in order: held-back frames hold back those behind them."""
    link, frames, rep = _rigsim([fault], seed=5)
    fb = link.stats.per_message["RIG_Feedback"]
    assert rep.faults_injected["delay"] > 50
    assert fb["counter_jump"] == 0 and fb["counter_repeat"] == 0 and link.stats.lost_frames == 0
    echoes = [int(rx.values["command_counter_echo"]) for _, rx, _ in frames if rx.name == "RIG_Feedback"]
    assert all((b - a) % 16 == 1 for a, b in zip(echoes, echoes[1:]))
    # whatever was held back at the end is still on its way; nothing else is missing
    assert 1000 - 5 <= len(echoes) <= 1000


@pytest.mark.parametrize("fault", ["duplicate:rate=0.1", "freeze_counter:at=0.3,duration=0.1"])
def test_duplicate_and_freeze_counter_show_as_counter_repeat(fault):
    link, _, rep = _rigsim([fault], seed=2)
    kind = fault.split(":")[0]
    repeats = link.stats.per_message["RIG_Feedback"]["counter_repeat"]
    assert repeats == rep.faults_injected[kind] > 0
    if kind == "freeze_counter":
        assert repeats == 100  # every frame of the 0.1 s window at 1 kHz
        # the counter resumes where it stopped: everything outside the window is valid
        assert link.stats.per_message["RIG_Feedback"]["valid"] == 900


def test_corrupt_shows_as_crc_error():
    link, _, rep = _rigsim(["corrupt:rate=0.05"], seed=3)
    assert link.stats.per_message["RIG_Feedback"]["crc_error"] == rep.faults_injected["corrupt"] > 0


def test_stuck_sensor_freezes_displacement():
    _, frames, _ = _rigsim(["stuck_sensor:at=0.3,duration=0.2"], volts=_sine)
    disp = [(k, rx.values["disp_m"]) for k, rx, _ in frames if rx.name == "RIG_Feedback" and rx.usable]
    stuck = {d for k, d in disp if 301 <= k < 499}
    moving = [d for k, d in disp if 500 <= k < 700]
    assert len(stuck) == 1
    assert statistics.pstdev(moving) > 100 * NOISE_M  # the piston moves +-mm under the 1 V sine


def test_noisy_sensor_widens_the_spread():
    """At rest (valve null): the spread is the transducer noise, or the injected 0.5 mm rms on top."""
    def spread(faults):
        _, frames, _ = _rigsim(faults, n=1500, seed=4)
        return statistics.pstdev(rx.values["disp_m"] for k, rx, _ in frames
                                 if rx.name == "RIG_Feedback" and rx.usable and k >= 500)

    quiet, noisy = spread([]), spread(["noisy_sensor:noise=0.5e-3"])
    # quantization 3.05 um/sqrt(12) = 0.9 um beside 5 um noise: 5.1 um; 20 % for filter and sampling
    assert quiet == pytest.approx(math.hypot(NOISE_M, 3.05e-6 / math.sqrt(12)), rel=0.2)
    # 1000 samples: relative standard error of a std 1/sqrt(2N) = 2.2 %; 5 sigma = 11 %
    assert noisy == pytest.approx(0.5e-3, rel=0.11)


def test_supply_loss_drops_supply_and_faults():
    _, frames, rep = _rigsim(["supply_loss:at=0.5"])
    supply = [(k, rx.values["supply_pa"]) for k, rx, _ in frames if rx.name == "RIG_Hydraulics" and rx.usable]
    assert all(p == pytest.approx(CFG.cylinder.supply_pressure_pa, abs=1e4) for k, p in supply if k < 499)
    assert all(p == 0.0 for k, p in supply if k > 501)
    status = [(k, rx.values) for k, rx, _ in frames if rx.name == "RIG_Status" and rx.usable]
    k_fault, v = next((k, v) for k, v in status if v["rig_state"] == rn.FAULT)
    assert abs(k_fault - 500) <= 1 and v["first_fault"] == rn.F_SUPPLY and v["fault_supply"] == 1
    assert rep.first_fault == "SUPPLY_LOSS"


# ------------------------------------------------------------------ lockstep reproducibility (rigsim)
def test_lockstep_is_bit_reproducible_for_a_seed():
    def payloads(seed):
        _, frames, _ = _rigsim(["noisy_sensor:at=0.2,duration=0.1", "corrupt:rate=0.01"], seed=seed,
                               n=600, volts=_sine)
        # RIG_Session's challenge is random on purpose: a run's log must not arm the next run
        return [p for _, rx, p in frames if rx.name != "RIG_Session"]

    a, b, c = payloads(9), payloads(9), payloads(10)
    assert a == b
    assert a != c  # the seed does reach the noise and the fault draws

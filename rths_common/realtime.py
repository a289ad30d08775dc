"""Real-time placement of a process on the loop path: SCHED_FIFO priority, CPU pinning, locked memory,
low C-state latency and a frozen GC, each where the OS permits it, with a record of what was refused.

Shared by the controller, the rig simulator and the hub relay (each enters it with its own role and
priority); the controller's deadline clock is :mod:`controller.runtime.timing`.
"""
from __future__ import annotations

import gc
import logging
import os
from dataclasses import asdict, dataclass

log = logging.getLogger(__name__)


# Real-time placement (docs/machine.md, "Real-time placement"). Priorities: the controller's deadline
# is the test's clock, so it preempts everything; the hub relays both directions and must not wait
# behind the rig's physics; the rig blocks in recv between frames. CPUs: the controller spins for the
# last ``spin_margin`` of each period, so it gets a CPU of its own (the last allowed one); the rig and
# any relay share the first. One SCHED_FIFO CPU may use at most sched_rt_runtime_us per
# sched_rt_period_us (95 % here) before the kernel throttles it for the rest of the second: no CPU
# may carry the controller's spin *and* the rig's and hub's work.
CONTROLLER_PRIORITY = 50
HUB_PRIORITY = 45
RIG_PRIORITY = 40
ROLES = ("controller", "rig", "hub", "probe")


def allowed_cpus() -> list[int]:
    """CPUs this process may run on (its affinity: honours ``taskset``), sorted; [] if unknown."""
    try:
        return sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return []


def default_cpu(role: str, cpus: list[int] | None = None) -> int | None:
    """The CPU a role is pinned to by default: the controller (and the probe, which stands in for
    it) on the last allowed CPU, the rig and the hub on the first (the same one when only one is
    allowed)."""
    if role not in ROLES:
        raise ValueError(f"expected a role in {ROLES}, got {role!r}")
    cpus = allowed_cpus() if cpus is None else sorted(cpus)
    if not cpus:
        return None
    return cpus[-1] if role in ("controller", "probe") else cpus[0]


@dataclass
class RealtimeSetup:
    """What the process asked for and got from the OS (recorded in run.json / the rig's report).

    ``notes`` are the refusals as sentences (what to do about them included); ``refused`` names them.
    """

    requested: bool = True
    role: str = "controller"
    sched_fifo: bool = False
    priority: int | None = None
    cpu: int | None = None
    mlockall: bool = False
    cpu_dma_latency: bool = False
    gc_frozen: bool = False
    granted: tuple[str, ...] = ()
    refused: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()
    why_not: str = ""  # when not requested: why (--no-rt, lockstep clock, ...)

    def summary(self) -> str:
        """One line: what was granted and what was refused."""
        if not self.requested:
            return f"real time ({self.role}): not requested ({self.why_not or 'off'}); normal priority"
        granted = ", ".join(self.granted) or "nothing"
        refused = ", ".join(self.refused) or "nothing"
        return f"real time ({self.role}): granted {granted}; refused {refused}"

    def as_dict(self) -> dict:
        d = asdict(self)
        d["summary"] = self.summary()
        return d


def not_requested(role: str, why: str) -> RealtimeSetup:
    """The record of a process that did not ask for real-time privileges (and why)."""
    return RealtimeSetup(requested=False, role=role, why_not=why)


_dma_latency_fd: int | None = None
_saved_affinity: set[int] | None = None
_memory_locked = False


def enter_realtime(*, priority: int = CONTROLLER_PRIORITY, cpu: int | None = None, use_fifo: bool = True,
                   role: str = "controller") -> RealtimeSetup:
    """Ask for SCHED_FIFO, a pinned core, locked memory and low C-state latency, where permitted.

    ``cpu`` None pins to :func:`default_cpu` of ``role``. Each privilege is optional: what is refused
    is noted (and logged once), never fatal. :func:`leave_realtime` undoes the scheduling class, the
    pinning (so that child processes started afterwards are not confined to this CPU), the memory
    lock, the C-state request and the GC freeze.
    """
    global _dma_latency_fd, _saved_affinity, _memory_locked
    notes: list[str] = []
    granted: list[str] = []
    refused: list[str] = []
    setup = RealtimeSetup(role=role)
    if cpu is None:
        cpu = default_cpu(role)
    if cpu is not None:
        try:
            before = os.sched_getaffinity(0)
            os.sched_setaffinity(0, {cpu})
            if _saved_affinity is None:
                _saved_affinity = before
            setup.cpu = cpu
            granted.append(f"CPU {cpu}")
        except (AttributeError, OSError, ValueError, OverflowError) as err:
            refused.append(f"CPU {cpu}")
            notes.append(f"CPU pinning to {cpu} refused: {err}")
    if use_fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            setup.sched_fifo = True
            setup.priority = priority
            granted.append(f"SCHED_FIFO {priority}")
        except (AttributeError, OSError, PermissionError) as err:
            refused.append(f"SCHED_FIFO {priority}")
            notes.append(f"SCHED_FIFO refused ({err}); running with normal priority: expect more "
                         f"late cycles (run as root or grant CAP_SYS_NICE / rtprio in limits.conf)")
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        MCL_CURRENT, MCL_FUTURE = 1, 2
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            setup.mlockall = True
            _memory_locked = True
            granted.append("mlockall")
        else:
            refused.append("mlockall")
            notes.append(f"mlockall refused (errno {ctypes.get_errno()}): page faults may stall cycles "
                         f"(raise RLIMIT_MEMLOCK or grant CAP_IPC_LOCK)")
    except OSError as err:
        refused.append("mlockall")
        notes.append(f"mlockall unavailable: {err}")
    if _dma_latency_fd is not None:
        setup.cpu_dma_latency = True
        granted.append("cpu_dma_latency 0")
    else:
        try:
            fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
            os.write(fd, (0).to_bytes(4, "little"))
            _dma_latency_fd = fd  # held open while in real time: closing it releases the request
            setup.cpu_dma_latency = True
            granted.append("cpu_dma_latency 0")
        except OSError as err:
            refused.append("cpu_dma_latency")
            notes.append(f"/dev/cpu_dma_latency not held: {err.strerror or err}")
    gc.collect()
    gc.freeze()
    setup.gc_frozen = True
    granted.append("gc frozen")
    setup.granted = tuple(granted)
    setup.refused = tuple(refused)
    setup.notes = tuple(notes)
    for note in notes:
        log.info("%s", note)
    return setup


def leave_realtime() -> None:
    """Back to normal scheduling on the CPUs allowed before :func:`enter_realtime`."""
    global _dma_latency_fd, _saved_affinity, _memory_locked
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass
    if _saved_affinity is not None:
        try:
            os.sched_setaffinity(0, _saved_affinity)
        except (AttributeError, OSError):
            pass
        _saved_affinity = None
    if _dma_latency_fd is not None:
        os.close(_dma_latency_fd)
        _dma_latency_fd = None
    if _memory_locked:
        try:
            import ctypes

            ctypes.CDLL(None).munlockall()
        except OSError:
            pass
        _memory_locked = False
    gc.unfreeze()

"""Know the machine before the test: kernel facts and a machine-speed calibration.

Two jobs, no I/O beyond reading ``/proc``, ``/sys`` and the kernel config (nothing printed, nothing
changed):

* :func:`read_facts` — preemption model (``uname -v``; with PREEMPT_DYNAMIC the active mode from
  debugfs when it is mounted, else the boot command line's ``preempt=`` or the build default from the
  kernel config), real-time throttling (``sched_rt_runtime_us`` / ``sched_rt_period_us``), CPUs and
  affinity, load average, clocksource, tick rate, hypervisor. Steal time comes from two
  :func:`read_cpu_times` snapshots around the probe (:func:`steal_pct`).
* :func:`calibrate` — a fixed pure-Python and a fixed numpy micro-benchmark, so that a figure measured
  here can be compared with one from another machine (issue 11, item 8).

The verdict on a probe is :mod:`controller.commands.machine_verdict`; the probe
:mod:`controller.commands.machine_probe`.

Every parser takes the text it parses, so the unit tests feed it samples.
"""
from __future__ import annotations

import gzip
import os
import re
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Mapping

__all__ = ["MachineFacts", "CpuTimes", "read_facts", "read_cpu_times", "steal_pct", "parse_uname_preemption",
           "parse_debugfs_preempt", "parse_kernel_config", "parse_proc_stat", "parse_cmdline_preempt",
           "preemption_line", "calibrate", "calibration_line", "format_facts"]

# ------------------------------------------------------------------------------------ parsers


def parse_uname_preemption(version: str) -> str:
    """The preemption model a kernel was built with, from ``uname -v`` (e.g. ``#1 SMP PREEMPT_DYNAMIC``).

    Returns ``"rt"`` (PREEMPT_RT), ``"dynamic"`` (PREEMPT_DYNAMIC: switchable at boot or in debugfs),
    ``"lazy"``, ``"full"`` (plain PREEMPT), or ``"none/voluntary"`` (the version string names none).
    """
    tokens = set(re.split(r"[\s,]+", version.upper()))
    if "PREEMPT_RT" in tokens:
        return "rt"
    if "PREEMPT_DYNAMIC" in tokens:
        return "dynamic"
    if "PREEMPT_LAZY" in tokens:
        return "lazy"
    if "PREEMPT" in tokens:
        return "full"
    return "none/voluntary"


def parse_debugfs_preempt(text: str) -> str | None:
    """The active mode from ``/sys/kernel/debug/sched/preempt``: ``none voluntary (full) lazy`` -> ``full``."""
    m = re.search(r"\((\w+)\)", text)
    return m.group(1) if m else None


def parse_cmdline_preempt(cmdline: str) -> str | None:
    """``preempt=MODE`` on the kernel command line (the boot-time choice of a dynamic kernel)."""
    m = re.search(r"(?:^|\s)preempt=(\w+)", cmdline)
    return m.group(1) if m else None


_CONFIG_MODES = (("CONFIG_PREEMPT_RT", "rt"), ("CONFIG_PREEMPT_LAZY", "lazy"), ("CONFIG_PREEMPT", "full"),
                 ("CONFIG_PREEMPT_VOLUNTARY", "voluntary"), ("CONFIG_PREEMPT_NONE", "none"))


def parse_kernel_config(text: str) -> dict[str, Any]:
    """Preemption default, dynamic switch and tick rate from a kernel ``.config``."""
    on = set()
    hz = None
    for line in text.splitlines():
        line = line.strip()
        if line.endswith("=y"):
            on.add(line[:-2])
        elif line.startswith("CONFIG_HZ="):
            try:
                hz = int(line.split("=", 1)[1])
            except ValueError:
                pass
    mode = next((name for key, name in _CONFIG_MODES if key in on), None)
    return {"preempt_default": mode, "preempt_dynamic": "CONFIG_PREEMPT_DYNAMIC" in on, "hz": hz,
            "no_hz_full": "CONFIG_NO_HZ_FULL" in on, "rt_group_sched": "CONFIG_RT_GROUP_SCHED" in on}


@dataclass(frozen=True)
class CpuTimes:
    """One ``/proc/stat`` snapshot: jiffies per CPU line (``cpu`` = all CPUs)."""

    total: dict[str, int]
    steal: dict[str, int]
    idle: dict[str, int]


def parse_proc_stat(text: str) -> CpuTimes:
    """The ``cpu``/``cpuN`` lines of ``/proc/stat``: user nice system idle iowait irq softirq steal ...

    ``total`` excludes guest and guest_nice (the kernel already counts them in user and nice).
    """
    total, steal, idle = {}, {}, {}
    for line in text.splitlines():
        parts = line.split()
        if not parts or not parts[0].startswith("cpu"):
            continue
        try:
            values = [int(v) for v in parts[1:]]
        except ValueError:
            continue
        values += [0] * (8 - len(values))
        total[parts[0]] = sum(values[:8])
        steal[parts[0]] = values[7]
        idle[parts[0]] = values[3] + values[4]
    return CpuTimes(total, steal, idle)


def steal_pct(before: CpuTimes, after: CpuTimes, cpu: str = "cpu") -> float | None:
    """Share of the CPU time the hypervisor gave to others between two snapshots, in percent."""
    try:
        dt = after.total[cpu] - before.total[cpu]
        ds = after.steal[cpu] - before.steal[cpu]
    except KeyError:
        return None
    if dt <= 0:
        return None
    return 100.0 * ds / dt


# ------------------------------------------------------------------------------------ facts

def _read(path: Path) -> str | None:
    try:
        return path.read_text(errors="replace")
    except OSError:
        return None


def _read_int(path: Path) -> int | None:
    text = _read(path)
    try:
        return int(text.strip()) if text is not None else None
    except ValueError:
        return None


def read_cpu_times(root: Path = Path("/")) -> CpuTimes | None:
    text = _read(Path(root) / "proc/stat")
    return parse_proc_stat(text) if text is not None else None


@dataclass
class MachineFacts:
    """What the kernel says about this machine (recorded in run.json, shown in the report)."""

    kernel: str = ""
    kernel_version: str = ""
    preempt_build: str = "unknown"          # from uname -v
    preempt_active: str = "unknown"         # the mode in force, or "unknown (...)"
    preempt_source: str = ""                # where preempt_active comes from
    preempt_config_default: str | None = None
    config_source: str | None = None        # /proc/config.gz or /boot/config-<release>
    hz: int | None = None
    rt_runtime_us: int | None = None
    rt_period_us: int | None = None
    cgroup_rt_runtime_us: int | None = None  # RT_GROUP_SCHED: the budget of our cpu cgroup
    cpu_count: int | None = None
    affinity: list[int] = field(default_factory=list)
    isolated_cpus: str = ""
    hypervisor: bool | None = None
    cpu_model: str = ""
    clocksource: str | None = None
    load_avg: tuple[float, float, float] | None = None
    boot_steal_pct: float | None = None     # since boot, all CPUs

    @property
    def rt_share(self) -> float | None:
        """The CPU share real-time tasks may use before the kernel throttles them (None: no limit)."""
        if self.rt_runtime_us is None or self.rt_period_us in (None, 0) or self.rt_runtime_us < 0:
            return None
        return self.rt_runtime_us / self.rt_period_us

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["rt_share"] = self.rt_share
        d["preemption"] = preemption_line(self)
        return d


def preemption_line(f: MachineFacts) -> str:
    return f"{f.preempt_build} build, active mode {f.preempt_active}" + (
        f"; {f.preempt_source}" if f.preempt_source else "")


def read_facts(root: Path = Path("/"), *, uname: os.uname_result | None = None) -> MachineFacts:
    """Read the facts (``root`` lets tests point at a fake tree). Unreadable files leave a field unknown."""
    root = Path(root)
    u = uname or os.uname()
    f = MachineFacts(kernel=u.release, kernel_version=u.version)
    f.preempt_build = parse_uname_preemption(u.version)
    cfg_text = None
    for path in (root / "proc/config.gz", root / "boot" / f"config-{u.release}"):
        try:
            raw = path.read_bytes()
        except OSError:
            continue
        try:
            cfg_text = gzip.decompress(raw).decode(errors="replace") if path.suffix == ".gz" else \
                raw.decode(errors="replace")
        except (OSError, EOFError):
            continue
        f.config_source = str(path)
        break
    cfg = parse_kernel_config(cfg_text) if cfg_text else {}
    f.preempt_config_default = cfg.get("preempt_default")
    f.hz = cfg.get("hz")
    if f.preempt_build == "dynamic":
        debugfs = _read(root / "sys/kernel/debug/sched/preempt")
        boot = parse_cmdline_preempt(_read(root / "proc/cmdline") or "")
        if debugfs is not None and parse_debugfs_preempt(debugfs):
            f.preempt_active, f.preempt_source = parse_debugfs_preempt(debugfs), "debugfs"
        else:
            f.preempt_active = "unknown (debugfs not mounted)"
            if boot:
                f.preempt_source = f"booted with preempt={boot}"
            elif f.preempt_config_default:
                f.preempt_source = (f"likely {f.preempt_config_default}: no preempt= at boot, build default "
                                    f"{f.preempt_config_default} in {f.config_source}")
    elif f.preempt_build == "none/voluntary" and f.preempt_config_default:
        f.preempt_active, f.preempt_source = f.preempt_config_default, str(f.config_source)
    else:
        f.preempt_active, f.preempt_source = f.preempt_build, "uname -v"
    f.rt_runtime_us = _read_int(root / "proc/sys/kernel/sched_rt_runtime_us")
    f.rt_period_us = _read_int(root / "proc/sys/kernel/sched_rt_period_us")
    f.cgroup_rt_runtime_us = _cgroup_rt_runtime(root)
    f.cpu_count = os.cpu_count() if root == Path("/") else None
    try:
        f.affinity = sorted(os.sched_getaffinity(0)) if root == Path("/") else []
    except (AttributeError, OSError):
        f.affinity = []
    f.isolated_cpus = (_read(root / "sys/devices/system/cpu/isolated") or "").strip()
    cpuinfo = _read(root / "proc/cpuinfo") or ""
    if cpuinfo:
        f.hypervisor = bool(re.search(r"^flags\s*:.*\bhypervisor\b", cpuinfo, re.M))
        m = re.search(r"^model name\s*:\s*(.+)$", cpuinfo, re.M)
        f.cpu_model = m.group(1).strip() if m else ""
    cs = _read(root / "sys/devices/system/clocksource/clocksource0/current_clocksource")
    f.clocksource = cs.strip() if cs else None
    load = (_read(root / "proc/loadavg") or "").split()
    try:
        f.load_avg = (float(load[0]), float(load[1]), float(load[2]))
    except (IndexError, ValueError):
        f.load_avg = None
    times = read_cpu_times(root)
    if times is not None and times.total.get("cpu"):
        f.boot_steal_pct = 100.0 * times.steal["cpu"] / times.total["cpu"]
    return f


def _cgroup_rt_runtime(root: Path) -> int | None:
    """cpu.rt_runtime_us of our cgroup-v1 cpu controller (0 there refuses SCHED_FIFO)."""
    text = _read(root / "proc/self/cgroup") or ""
    for line in text.splitlines():
        parts = line.split(":", 2)
        if len(parts) == 3 and "cpu" in parts[1].split(","):
            return _read_int(root / "sys/fs/cgroup/cpu" / parts[2].lstrip("/") / "cpu.rt_runtime_us")
    return None


# ------------------------------------------------------------------------------------ calibration

PYTHON_LOOP_STEPS = 10_000_000
REFERENCE_PYTHON_LOOP_S = 1.54  # machine A of docs/benchmarks.md, where the first real-time figures were taken
NUMPY_REPS, NUMPY_MATRIX_N, NUMPY_VECTOR_N = 200, 64, 100_000


# Run at module level (names are globals, as in a script or ``python -c``), as the reference figure is
# defined; the same loop inside a function (fast locals) runs about twice as fast.
PYTHON_LOOP_SOURCE = """
t0 = perf_counter()
total = 0
for i in range(10_000_000):
    total += i
elapsed_s = perf_counter() - t0
"""


def _python_loop() -> float:
    """10 M steps of ``for i in range(n): total += i`` at module level (seconds)."""
    scope: dict[str, Any] = {"perf_counter": time.perf_counter}
    exec(compile(PYTHON_LOOP_SOURCE, "<calibration>", "exec"), scope)  # noqa: S102 - fixed source above
    if scope["total"] != PYTHON_LOOP_STEPS * (PYTHON_LOOP_STEPS - 1) // 2:  # pragma: no cover
        raise RuntimeError("calibration loop miscounted")
    return float(scope["elapsed_s"])


def _numpy_chain() -> float:
    """200 x (a 64x64 matmul + a 100k-element ufunc chain sqrt(|sin(x)*1.5 + cos(x)|)) (seconds)."""
    import numpy as np

    rng = np.random.default_rng(0)
    a = rng.standard_normal((NUMPY_MATRIX_N, NUMPY_MATRIX_N))
    b = rng.standard_normal((NUMPY_MATRIX_N, NUMPY_MATRIX_N))
    c = np.empty_like(a)
    x = rng.standard_normal(NUMPY_VECTOR_N)
    y = np.empty_like(x)
    z = np.empty_like(x)
    t0 = time.perf_counter()
    for _ in range(NUMPY_REPS):
        np.matmul(a, b, out=c)
        np.sin(x, out=y)
        np.multiply(y, 1.5, out=y)
        np.cos(x, out=z)
        np.add(y, z, out=y)
        np.abs(y, out=y)
        np.sqrt(y, out=y)
    return time.perf_counter() - t0


def calibrate(repeat: int = 1) -> dict[str, Any]:
    """The machine-speed calibration: best of ``repeat`` runs of each micro-benchmark (seconds)."""
    import platform

    import numpy as np

    if repeat < 1:
        raise ValueError(f"expected repeat >= 1, got {repeat}")
    py = [_python_loop() for _ in range(repeat)]
    nps = [_numpy_chain() for _ in range(repeat)]
    return {"python_loop_s": min(py), "numpy_s": min(nps), "python_loop_runs_s": py, "numpy_runs_s": nps,
            "repeat": repeat, "reference_python_loop_s": REFERENCE_PYTHON_LOOP_S,
            "slower_than_reference": min(py) / REFERENCE_PYTHON_LOOP_S,
            "python": platform.python_version(), "numpy": np.__version__,
            "load_avg": _loadavg()}


def _loadavg() -> float | None:
    try:
        return os.getloadavg()[0]
    except OSError:
        return None


def calibration_line(cal: Mapping[str, Any]) -> str:
    """One line for the top of a benchmark's output."""
    load = cal.get("load_avg")
    return (f"machine speed: pure-Python 10 M-step loop {cal['python_loop_s']:.2f} s "
            f"({cal['slower_than_reference']:.2f}x the issue-11 reference's {REFERENCE_PYTHON_LOOP_S} s), "
            f"numpy {NUMPY_REPS} x ({NUMPY_MATRIX_N}x{NUMPY_MATRIX_N} matmul + 100k ufunc chain) "
            f"{cal['numpy_s']:.3f} s; python {cal['python']}, numpy {cal['numpy']}"
            + (f", load average {load:.2f}" if load is not None else ""))


# ------------------------------------------------------------------------------------ text

def format_facts(f: MachineFacts) -> list[str]:
    rt = ("no RT throttling" if f.rt_runtime_us == -1 else
          f"RT throttling {f.rt_runtime_us} us per {f.rt_period_us} us"
          + (f" ({100 * f.rt_share:.0f} % of a CPU)" if f.rt_share is not None else ""))
    load = "/".join(f"{v:.2f}" for v in f.load_avg) if f.load_avg else "?"
    return [f"kernel {f.kernel}: preemption {preemption_line(f)}; HZ {f.hz or '?'}",
            f"{rt}; CPUs {f.cpu_count}, allowed {','.join(map(str, f.affinity)) or '?'}"
            + (f", isolated {f.isolated_cpus}" if f.isolated_cpus else "")
            + f"; clocksource {f.clocksource or '?'}; load average {load}"
            + ("; virtual machine" if f.hypervisor else "")]

"""``rths run``: resolve a test, open the bus, run the loop, and leave a complete run folder."""
from __future__ import annotations

import json
import logging
import platform
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from controller.config.testdef import TestConfig, check_parts
from controller.reports import run_metrics
from controller.runtime.loop import ArrayTarget, ControlLoop, LoopResult, TargetSource
from controller.runtime.telemetry import RunFolder, export_can_log, read_telemetry
from rths_common import jit, tomlconfig
from rths_common.errors import ConfigError
from rths_common.link import bus as busmod
from rths_common.link.codec import Link, load_database
from rths_common.realtime import enter_realtime, leave_realtime, not_requested

log = logging.getLogger(__name__)


def make_run_dir(out: Path | None, name: str) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    slug = "".join(ch if ch.isalnum() or ch in "-_" else "-" for ch in name.lower()).strip("-")[:40]
    base = Path(out) if out is not None else Path("runs")
    path = base / f"{stamp}_{slug or 'test'}"
    i = 1
    while path.exists():
        path = base / f"{stamp}_{slug or 'test'}-{i}"
        i += 1
    return path


def build_source(cfg: TestConfig, base_dir: Path | None) -> TargetSource:
    dt = 1.0 / cfg.test.rate_hz
    if cfg.test.kind == "tracking":
        from controller.config import targets

        target_cfg = targets.target_from_mapping(cfg.target, source="test file", prefix="target")
        return ArrayTarget(targets.generate(target_cfg, dt, base_dir=base_dir))
    from controller.config.hybrid_source import build_hybrid_source

    return build_hybrid_source(cfg, base_dir)


def compute_metrics(cfg: TestConfig, tel: np.ndarray, result: LoopResult | None, link_stats: dict | None,
                    source: TargetSource | None = None, noise_rms_m: float | None = None) -> dict[str, Any]:
    """metrics.json of a run that ended (the report of a killed run calls the same function)."""
    outcome = None if result is None else {
        "final_state": result.final_state, "abort_reason": result.abort_reason, "abort_detail": result.abort_detail,
        "rig_first_fault": result.rig_first_fault, "indications": result.indications, "events": result.events,
        "stalls": result.stalls, "injection": result.injection}
    return run_metrics.compute_metrics(metrics_header(cfg), tel, dt_s=1.0 / cfg.test.rate_hz,
                                       late_fraction=cfg.safety.late_fraction, outcome=outcome,
                                       link_stats=link_stats, source=source, noise_rms_m=noise_rms_m)


def metrics_header(cfg: TestConfig) -> dict[str, Any]:
    """The first keys of metrics.json: what test ran, how."""
    return {"test": cfg.test.name, "kind": cfg.test.kind, "rate_hz": cfg.test.rate_hz, "clock": cfg.test.clock,
            "compensator": cfg.compensation.name, "control_law": cfg.control.law}


def run_test(cfg: TestConfig, *, bus_spec: busmod.BusSpec, out_dir: Path | None, base_dir: Path | None,
             dbc: str | None = None, stop=None, progress: Callable[[dict], None] | None = None,
             reset_rig: bool = False, realtime_privileges: bool = True,
             run_dir: Path | None = None, cpu: int | None = None,
             machine: dict[str, Any] | None = None) -> tuple[Path, dict[str, Any]]:
    """Run one test; returns the run folder and its metrics. Expected errors raise before anything moves.

    ``cpu`` pins the real-time loop (default: the last allowed CPU, :func:`rths_common.realtime.default_cpu`).
    ``machine`` is a machine check already made (:meth:`controller.commands.machine_probe.MachineCheck.as_dict`,
    with its probe and verdict); without one a real-time run records the kernel facts only.
    """
    db = load_database(dbc)
    check_parts(cfg, "test definition")  # (load_test did this already for files; sweeps build in code)
    try:
        source = build_source(cfg, base_dir)  # record errors surface here, before the bus opens
    except MemoryError as err:  # a test too long (or too finely sampled) to precompute
        raise ConfigError(f"the test is too long to precompute at {cfg.test.rate_hz:g} Hz ({err}): "
                          f"shorten it or lower rate_hz", source="test definition") from None
    law_keys, comp_keys = _diagnostic_keys(cfg)
    path = run_dir or make_run_dir(out_dir, cfg.test.name)
    run = RunFolder(path, [f"law_{k}" for k in law_keys] + [f"comp_{k}" for k in comp_keys],
                    cfg.output.chunk_cycles)
    run.write_text("config.toml", tomlconfig.dumps(cfg))
    meta = {"test": cfg.test.name, "bus": bus_spec.describe(), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "start_wall_time": time.time(), "python": platform.python_version(), "host": platform.node(),
            "numerical_kernels": jit.status()}
    if machine is None and cfg.test.clock == "realtime":
        from controller.commands.machine import read_facts
        from controller.commands.machine_probe import MachineCheck

        machine = MachineCheck(facts=read_facts()).as_dict()
    if machine is not None:
        meta["machine"] = machine
    run.write_json("run.json", meta)
    bus = busmod.open_bus(bus_spec)
    if bus_spec.interface == busmod.HUB:
        from rths_common.link.hub import read_status

        meta["relay"] = read_status(bus_spec.hub_port)
    from controller.commands.buscheck import check_bus
    from rths_common.errors import BusError

    chk = check_bus(bus_spec, bus, rate_hz=cfg.test.rate_hz, expected_bitrate=cfg.test.bitrate_bit_per_s)
    meta["interface_check"] = chk.as_dict()
    run.write_json("run.json", meta)
    if not chk.ok:
        bus.shutdown()
        run.close()
        raise BusError(f"interface check failed before anything moved: {'; '.join(chk.problems)} "
                       f"(details in {path / 'run.json'})")
    link = Link("RTHS", db)
    setup = None
    monitor = None
    try:
        monitor = _monitor_publisher(cfg, run, stop)
        stop = monitor.stop_event if monitor is not None else stop
        loop = ControlLoop(bus, link, cfg, source, run, progress=progress, stop=stop, reset_rig=reset_rig,
                           monitor=monitor)
        if monitor is not None:
            from controller.monitor.publisher import loop_snapshot

            monitor.attach(lambda: loop_snapshot(loop))
        if cfg.test.clock == "realtime" and realtime_privileges:
            setup = enter_realtime(role="controller", cpu=cpu)
            meta["realtime"] = setup.as_dict()
            log.info("%s", setup.summary())
        else:
            meta["realtime"] = not_requested(
                "controller", "lockstep clock" if cfg.test.clock != "realtime" else "--no-rt").as_dict()
        run.write_json("run.json", meta)
        result = loop.execute()
        if monitor is not None:  # the final state and why, for a page that is open
            monitor.attach(lambda: {**loop_snapshot(loop), "final_state": result.final_state,
                                    "abort_reason": result.abort_reason})
            monitor.publish()
            meta["monitor"] = {"publishes": monitor.sent, "dropped": monitor.dropped,
                               "stop_requests": monitor.stop_requests}
            run.write_json("run.json", meta)
    finally:
        if monitor is not None:
            monitor.close()
        if setup is not None:
            leave_realtime()
        bus.shutdown()
        run.close()
    tel = read_telemetry(path)
    metrics = compute_metrics(cfg, tel, result, link.stats.as_dict(), source,
                              noise_rms_m=getattr(source, "noise_rms_m", None))
    try:
        run.write_json("metrics.json", metrics)
        if cfg.output.can_log != "none":
            export_can_log(path, cfg.output.can_log, meta["start_wall_time"])
        if hasattr(source, "save"):
            source.save(path)
    except OSError as err:  # disk full after the run: the rig is released already, the data kept so far
        from rths_common.errors import OutputError

        raise OutputError(f"the test ended {result.final_state}, but its run folder {path} cannot be written "
                          f"({err.strerror or err}): it keeps the {len(tel)} telemetry rows written before") from err
    if cfg.output.report:
        try:
            from controller.reports.report import build_report

            build_report(path)
        except ImportError:  # pragma: no cover - report module not installed in a minimal build
            log.warning("report module unavailable; run folder has data only")
    return path, metrics


def _diagnostic_keys(cfg: TestConfig) -> tuple[tuple[str, ...], tuple[str, ...]]:
    from controller.compensation import REGISTRY
    from controller.control.law import DIAGNOSTIC_KEYS

    comp = REGISTRY.get(cfg.compensation.name)
    return tuple(DIAGNOSTIC_KEYS), tuple(comp.DIAGNOSTIC_KEYS) if comp else ()


def load_metrics(run_dir: Path) -> dict[str, Any] | None:
    p = Path(run_dir) / "metrics.json"
    return json.loads(p.read_text()) if p.exists() else None


def _monitor_publisher(cfg: TestConfig, run: RunFolder, stop):
    """A publisher to a running ``rths monitor`` (None without one, or with ``RTHS_MONITOR=0``).

    Its STOP sets ``stop`` (a new event when the caller passed none), the event Ctrl-C sets."""
    import os
    import threading

    if os.environ.get("RTHS_MONITOR", "1") == "0":
        return None
    from controller.monitor.publisher import connect

    columns = run.telemetry.dtype.names
    monitor = connect(columns, cfg.test.rate_hz, stop if stop is not None else threading.Event())
    if monitor is not None:
        run.event("monitor", udp_port=monitor._addr[1], publish_every_cycles=monitor.publish_every)
    return monitor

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
from controller.runtime.loop import ArrayTarget, ControlLoop, LoopResult, TargetSource
from controller.runtime.safety import RUNNING, STATE_CODE
from controller.runtime.telemetry import RunFolder, export_can_log, fault_events, read_telemetry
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


def _pct(values: np.ndarray, qs=(50, 99, 99.9)) -> dict[str, float]:
    if values.size == 0:
        return {"p50": float("nan"), "p99": float("nan"), "p999": float("nan"), "max": float("nan")}
    p = np.percentile(values, qs)
    return {"p50": float(p[0]), "p99": float(p[1]), "p999": float(p[2]), "max": float(values.max())}


def compute_metrics(cfg: TestConfig, tel: np.ndarray, result: LoopResult | None, link_stats: dict | None,
                    source: TargetSource | None = None, noise_rms_m: float | None = None) -> dict[str, Any]:
    """metrics.json from the telemetry of a run (also used by ``rths report`` on a killed run)."""
    from controller.reports import metrics as mt

    dt = 1.0 / cfg.test.rate_hz
    running = tel[tel["state"] == STATE_CODE[RUNNING]]
    out: dict[str, Any] = {"test": cfg.test.name, "kind": cfg.test.kind, "rate_hz": cfg.test.rate_hz,
                           "clock": cfg.test.clock, "compensator": cfg.compensation.name,
                           "control_law": cfg.control.law, "cycles": int(len(tel)),
                           "running_cycles": int(len(running))}
    if len(running) > 10:
        target = running["target_m"]
        measured = running["measured_m"]
        ok = np.isfinite(measured)
        tr = mt.tracking_metrics(target[ok], measured[ok], dt)
        if noise_rms_m:
            tr["J2_noise_floor_pct"] = mt.j2_noise_floor_pct(noise_rms_m, target[ok])
        out["tracking"] = tr
    period = tel["period_us"][1:].astype(float)
    period = period[period > 0]
    nominal_us = dt * 1e6
    late = tel["lateness_us"].astype(float)
    out["timing"] = {
        "nominal_period_us": nominal_us,
        "period_error_us": _pct(np.abs(period - nominal_us)),
        "lateness_us": _pct(late),
        "compute_us": _pct(tel["compute_us"].astype(float)),
        "missed_cycles": int(np.sum(late > cfg.safety.late_fraction * nominal_us)),
        "late_over_0_5ms": int(np.sum(late > 500.0)),
        "cycles": int(len(tel)),
    }
    if link_stats is not None:
        out["frames"] = {"sent": link_stats["sent"], "received": link_stats["received_total"],
                         "classes": link_stats["classes"], "lost_frames": link_stats["lost_frames"]}
    if result is not None:
        out["final_state"] = result.final_state
        out["abort_reason"] = result.abort_reason
        out["abort_detail"] = result.abort_detail
        out["rig_first_fault"] = result.rig_first_fault
        out["indications"] = result.indications
        out["faults"] = fault_events(result.events)
    if source is not None and hasattr(source, "metrics"):
        out["rths"] = source.metrics(running)
    if result is not None and (result.stalls or result.injection):
        from controller.reports.ridethrough import stall_metrics

        arrays = source.arrays() if source is not None and hasattr(source, "arrays") else None
        out["ride_through"] = stall_metrics(tel, result.events, dt, substructure=arrays,
                                            injection=result.injection)
        out["ride_through"]["stalls_total"] = result.stalls
    return out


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
    try:
        loop = ControlLoop(bus, link, cfg, source, run, progress=progress, stop=stop, reset_rig=reset_rig)
        if cfg.test.clock == "realtime" and realtime_privileges:
            setup = enter_realtime(role="controller", cpu=cpu)
            meta["realtime"] = setup.as_dict()
            log.info("%s", setup.summary())
        else:
            meta["realtime"] = not_requested(
                "controller", "lockstep clock" if cfg.test.clock != "realtime" else "--no-rt").as_dict()
        run.write_json("run.json", meta)
        result = loop.execute()
    finally:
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

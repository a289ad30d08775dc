#!/usr/bin/env python3
"""What the live monitor costs the loop (issue 15): a microbenchmark of the publisher, then real-time runs
with and without the page open, interleaved.

1. ``cycle()`` of :class:`controller.monitor.publisher.MonitorPublisher` with a record as wide as an OSI +
   MCS run's, to a live UDP socket on 127.0.0.1 that nobody reads (the kernel queues, then drops): blocks
   of 20,000 calls alternating with blocks of the same loop without the call; ns per cycle (median of
   blocks) and the per-publish cost (p50 / p99 / max of one ``publish()``).
2. ``--runs N``: N pairs of the same real-time test (``rig-sim run`` + ``rths run``, the tools/bench_loop.py
   test: multisine, OSI, MCS+PID), one without any monitor (``RTHS_MONITOR=0``) and one with
   ``rths monitor`` serving a headless Chromium that has the page open (it reports its update rate),
   alternating; period error p99 and compute p50 from each run's metrics.json.

3. ``--page-runs N``: the page's own update rate, N times: ``rths monitor`` (``--monitor-tree`` runs it
   from another checkout, to compare pages interleaved), a hybrid test (El Centro + 60 s of free
   vibration, seven plots; ``--clock lockstep`` in-process, or ``realtime`` against ``rig-sim run``) and
   headless Chromium with the page open. An *update* is a server snapshot (a datagram, its ``seq``)
   newly drawn into the page: the page's ``rthsStats().draws`` over ``--page-s`` seconds of RUNNING,
   beside the datagrams the monitor received in the same seconds (the most the page could draw).

    python tools/bench_monitor.py --runs 3 --duration 20
    python tools/bench_monitor.py --page-runs 3 --page-s 10 --clock lockstep [--monitor-tree /work/main]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench_loop import TEST  # noqa: E402  (the same test as the loop benchmark)

from tests.kits.browser import Chromium, group_cpu_s  # noqa: E402  (headless Chromium over DevTools)


def micro(blocks: int = 30, n: int = 20000) -> None:
    from controller.monitor.publisher import MonitorPublisher

    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    cols = [f"c{i}" for i in range(40)]  # 14 base + law_* + comp_* of an OSI + MCS run: about 40
    pub = MonitorPublisher(sink.getsockname()[1], "0" * 32, cols, 1000.0)
    pub.attach(lambda: {"state": "RUNNING", "cycle": 1, "classes": {"valid": 1, "crc_error": 0}, "stalls": 0})
    rec = tuple(float(i) * 1.000001 for i in range(40))
    clock = time.perf_counter_ns
    with_ns, without_ns = [], []
    for _ in range(blocks):
        t0 = clock()
        for _ in range(n):
            pass
        without_ns.append((clock() - t0) / n)
        cycle = pub.cycle
        t0 = clock()
        for _ in range(n):
            cycle(rec)
        with_ns.append((clock() - t0) / n)
    one = []
    for _ in range(2000):
        for _ in range(pub.decimate * 2):
            pub._rows.extend(rec)
            pub._n_rows += 1
        t0 = clock()
        pub.publish()
        one.append((clock() - t0) / 1e3)
    one.sort()
    extra = statistics.median(with_ns) - statistics.median(without_ns)
    print(f"publisher: {extra:.0f} ns per cycle added (median of {blocks} interleaved blocks of {n}; "
          f"publish every {pub.publish_every} cycles, a row every {pub.decimate}); one publish() p50 "
          f"{one[len(one) // 2]:.1f} / p99 {one[int(0.99 * len(one))]:.1f} / max {one[-1]:.1f} µs; "
          f"sent {pub.sent}, dropped {pub.dropped}", flush=True)


def _run(test: Path, out: Path, env: dict) -> dict:
    rig = subprocess.Popen([sys.executable, "-m", "rig_sim", "run", "--quiet", "--rate", "1000"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        rig.stdout.readline()
        res = subprocess.run([sys.executable, "-m", "controller", "run", str(test), "--json", "--quiet",
                              "--out", str(out)], capture_output=True, text=True, env=env)
    finally:
        rig.send_signal(signal.SIGTERM)
        rig.wait(timeout=30)
    return json.loads(res.stdout)


def runs(n: int, duration: float) -> None:
    out = Path(tempfile.mkdtemp(prefix="bench_monitor_"))
    test = out / "loop_1000.toml"
    test.write_text(TEST.format(rate=1000.0, duration=duration, timeout_cycles=200))
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        raise SystemExit("no chromium: the page cannot be opened")
    base = dict(os.environ)
    print("| run | page | cycles | period error p99 (µs) | compute p50 (µs) | late > 0.5 ms | monitor publishes "
          "/ dropped | page updates/s (1 / median gap) | browser + monitor CPU (of one core) | final |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    rows: dict[bool, list] = {False: [], True: []}
    for k in range(n):
        for page in (False, True):
            env = dict(base)
            procs = []
            if page:
                env["RTHS_MONITOR_FILE"] = str(out / "monitor.json")
                mon = subprocess.Popen([sys.executable, "-m", "controller", "monitor", "--port", "0"],
                                       stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env,
                                       start_new_session=True)
                procs.append(mon)
                url = next(line.split()[1] for line in mon.stdout if line.startswith("open http://"))
                browser = Chromium(chromium)
                browser.navigate(url, settle_s=3.0)  # the page loaded and polling
            else:
                env["RTHS_MONITOR"] = "0"
            page_rate = cpu = "-"
            try:
                if page:
                    cpu0, wall0 = browser.cpu_s() + group_cpu_s(mon.pid), time.monotonic()
                m = _run(test, out, env)
                if page:  # what the page counted: updates drawn per second since it opened
                    st = browser.evaluate("window.rthsStats()")
                    page_rate = (f"{1000 / st['median_interval_ms']:.1f} (p90 gap {st['p90_interval_ms']:.0f} ms)"
                                 if st["median_interval_ms"] else "-")
                    used = browser.cpu_s() + group_cpu_s(mon.pid) - cpu0
                    cpu = f"{100 * used / (time.monotonic() - wall0):.0f} %"
            finally:
                if page:
                    browser.close()
                for p in reversed(procs):
                    p.terminate()
                    p.wait(timeout=20)
            t = m["timing"]
            info = json.loads((Path(m["run_dir"]) / "run.json").read_text()).get("monitor") or {}
            rows[page].append((t["period_error_us"]["p99"], t["compute_us"]["p50"]))
            print(f"| {k + 1} | {'open' if page else 'none'} | {t['cycles']} | {t['period_error_us']['p99']:.0f} | "
                  f"{t['compute_us']['p50']:.1f} | {t['late_over_0_5ms']} | {info.get('publishes', '-')} / "
                  f"{info.get('dropped', '-')} | {page_rate} | {cpu} | {m['final_state']} "
                  f"{m.get('abort_reason') or ''} |", flush=True)
            time.sleep(2.0)
    for page in (False, True):
        pe = statistics.median(r[0] for r in rows[page])
        cu = statistics.median(r[1] for r in rows[page])
        print(f"median over runs, page {'open' if page else 'none'}: period error p99 {pe:.0f} µs, "
              f"compute p50 {cu:.1f} µs")
    print(f"\nrun folders: {out}", file=sys.stderr)


HYBRID = Path(__file__).resolve().parents[1] / "controller" / "config" / "scenarios" / "hybrid_vrths_elcentro.toml"


def _get(url: str) -> dict:
    import urllib.request

    with urllib.request.urlopen(url, timeout=30) as r:
        return json.loads(r.read())


def _sample(browser: Chromium, base: str, token: str, run_id: int) -> tuple[float, int, int, str]:
    """(time, updates the page drew, datagrams the monitor received, state); the monitor's answer without
    samples (all after t = 1e12 s of its run)."""
    st = _get(f"{base}/api/state?token={token}&after=1e12&run={run_id}")
    return time.monotonic(), browser.evaluate("window.rthsStats().draws"), st["seq"], st["snapshot"].get("state")


def page_runs(n: int, seconds: float, clock: str, tree: Path | None) -> None:
    import urllib.request

    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        raise SystemExit("no chromium: the page cannot be opened")
    out = Path(tempfile.mkdtemp(prefix="bench_monitor_page_"))
    print(f"page from {tree or 'this tree'}, {clock} hybrid run, {seconds:.0f} s of RUNNING per run")
    print("| run | load avg | page updates/s | datagrams/s at the monitor | drawn / received | update gap p50 / p90 "
          "(ms) | browser + monitor CPU (of one core) | state at the end |")
    print("|---|---|---|---|---|---|---|---|")
    rates = []
    for k in range(n):
        env = {**os.environ, "RTHS_MONITOR_FILE": str(out / "monitor.json")}
        mon_env = dict(env, PYTHONPATH=str(tree)) if tree else env
        procs: list[subprocess.Popen] = []
        browser = None
        try:
            mon = subprocess.Popen([sys.executable, "-m", "controller", "monitor", "--port", "0"],
                                   stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=mon_env,
                                   cwd=tree, start_new_session=True)
            procs.append(mon)
            url = next(line.split()[1] for line in mon.stdout if line.startswith("open http://"))
            base, token = url.split("/?token=")
            args = [sys.executable, "-m", "controller", "run", str(HYBRID), "--set", "hybrid.pad_s=60", "--no-report",
                    "--json", "--quiet", "--out", str(out / "runs")]
            if clock == "lockstep":
                args += ["-i", "rigsim", "-c", "default", "--bus-option", "rate_hz=1000", "--clock", "lockstep"]
            else:
                rig = subprocess.Popen([sys.executable, "-m", "rig_sim", "run", "--quiet", "--rate", "1000"],
                                       stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
                procs.append(rig)
                rig.stdout.readline()
            run = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
            procs.append(run)
            deadline = time.monotonic() + 120
            while _get(f"{base}/api/state?token={token}")["snapshot"].get("state") != "RUNNING":
                if run.poll() is not None or time.monotonic() > deadline:
                    raise SystemExit("the run ended or never reached RUNNING")
                time.sleep(0.2)
            browser = Chromium(chromium)
            browser.navigate(url, settle_s=3.0)

            cpu0 = browser.cpu_s() + group_cpu_s(mon.pid)
            run_id = _get(f"{base}/api/state?token={token}")["run_id"]
            t0, d0, s0, _ = _sample(browser, base, token, run_id)
            time.sleep(seconds)
            t1, d1, s1, state = _sample(browser, base, token, run_id)
            cpu = 100 * (browser.cpu_s() + group_cpu_s(mon.pid) - cpu0) / (t1 - t0)
            stats = browser.evaluate("window.rthsStats()")
            rate = (d1 - d0) / (t1 - t0)
            rates.append(rate)
            gap = f"{stats['median_interval_ms']:.0f} / {stats['p90_interval_ms']:.0f}" \
                if stats.get("median_interval_ms") else "-"
            print(f"| {k + 1} | {os.getloadavg()[0]:.1f} | {rate:.1f} | {(s1 - s0) / (t1 - t0):.1f} | {d1 - d0} / "
                  f"{s1 - s0} | {gap} | {cpu:.0f} % | {state} |", flush=True)
            req = urllib.request.Request(f"{base}/api/stop", method="POST", data=b"", headers={"X-RTHS-Token": token})
            urllib.request.urlopen(req, timeout=30).read()
            run.wait(timeout=120)
        finally:
            if browser is not None:
                browser.close()
            for p in reversed(procs):
                if p.poll() is None:
                    p.terminate()
                    p.wait(timeout=30)
        time.sleep(2.0)
    print(f"median page updates/s over {n} runs: {statistics.median(rates):.1f} (min {min(rates):.1f})")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=0, help="pairs of real-time runs (0: microbenchmark only)")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--page-runs", type=int, default=0, help="runs measuring the page's own update rate")
    ap.add_argument("--page-s", type=float, default=10.0, help="seconds of RUNNING measured per page run")
    ap.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep", help="the page runs' clock")
    ap.add_argument("--monitor-tree", type=Path, help="run rths monitor from this checkout (compare pages)")
    args = ap.parse_args()
    from controller.commands.machine import calibrate, calibration_line

    print(calibration_line(calibrate()), flush=True)
    print(f"load average {os.getloadavg()[0]:.2f}", flush=True)
    if args.page_runs:
        page_runs(args.page_runs, args.page_s, args.clock, args.monitor_tree)
        return 0
    micro()
    if args.runs:
        runs(args.runs, args.duration)
    return 0


if __name__ == "__main__":
    sys.exit(main())

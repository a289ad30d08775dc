#!/usr/bin/env python3
"""Screenshot of the live monitor during a lockstep hybrid run (docs/monitor.png).

Starts ``rths monitor`` (its own discovery file), a lockstep run of a hybrid scenario with the rig
simulator in-process, opens the page in headless Chromium once the run is RUNNING, waits, saves the
screenshot, then presses the page's STOP (the run ramps out).

    python tools/monitor_screenshot.py docs/monitor.png [--scenario hybrid_vrths_elcentro.toml] [--wait 8]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from tests.kits.browser import Chromium  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out")
    ap.add_argument("--scenario", default="hybrid_vrths_elcentro.toml")
    ap.add_argument("--wait", type=float, default=8.0, help="seconds of RUNNING before the screenshot")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="monitor_shot_"))
    env = {**os.environ, "RTHS_MONITOR_FILE": str(tmp / "monitor.json")}
    mon = subprocess.Popen([sys.executable, "-m", "controller", "monitor", "--port", "0"], stdout=subprocess.PIPE,
                           stderr=subprocess.DEVNULL, text=True, env=env)
    run = None
    browser = None
    try:
        url = next(line.split()[1] for line in mon.stdout if line.startswith("open http://"))
        scenario = ROOT / "controller" / "config" / "scenarios" / args.scenario
        run = subprocess.Popen([sys.executable, "-m", "controller", "run", str(scenario), "-i", "rigsim", "-c",
                                "default", "--bus-option", "rate_hz=1000", "--clock", "lockstep", "--no-report",
                                "--json", "--out", str(tmp / "runs")], stdout=subprocess.PIPE,
                               stderr=subprocess.DEVNULL, text=True, env=env)
        base, token = url.split("/?token=")
        while True:
            with urllib.request.urlopen(f"{base}/api/state?token={token}", timeout=10) as r:
                if json.loads(r.read())["snapshot"].get("state") == "RUNNING":
                    break
            if run.poll() is not None:
                raise SystemExit("the run ended before RUNNING")
            time.sleep(0.2)
        browser = Chromium(shutil.which("chromium") or "chromium", width=1400, height=980)
        browser.navigate(url, settle_s=args.wait)
        browser.screenshot(Path(args.out))
        rate = browser.evaluate("document.getElementById('rate').textContent")
        print(f"screenshot: {args.out}; page: {rate} updates/s; {browser.evaluate('window.rthsStats()')}")
        browser.evaluate("document.getElementById('stop').click()")
        out, _ = run.communicate(timeout=120)
        m = json.loads(out)
        print(f"after STOP: {m['final_state']} ({m.get('abort_reason')}), run folder {m['run_dir']}")
    finally:
        if browser is not None:
            browser.close()
        for p in (run, mon):
            if p is not None and p.poll() is None:
                p.terminate()
                p.wait(timeout=20)
    return 0


if __name__ == "__main__":
    sys.exit(main())

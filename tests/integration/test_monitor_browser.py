"""`rths monitor` in a real browser (headless Chromium over DevTools) during a lockstep run (issue 15):
the numbers change, the page's STOP ends the run in its operator-stop state with a complete run folder,
requests without the token are refused, and a finished run replays with a time slider."""
from __future__ import annotations

import json
import os
import re
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from controller.runtime.telemetry import read_events, read_telemetry
from tests.conftest import REPO, start
from tests.integration.test_controller_run import _stop
from tests.kits.browser import Chromium, find_chromium

pytestmark = [pytest.mark.integration, pytest.mark.slow]

CHROMIUM = find_chromium()
SINE = REPO / "tests" / "files" / "sine_1hz_10mm.toml"
# long enough that the STOP arrives during RUNNING on a slow machine (lockstep runs at ~1-3 kHz here)
LOCKSTEP = ("-i", "rigsim", "-c", "default", "--bus-option", "rate_hz=1000", "--clock", "lockstep",
            "--no-report", "--json")

needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="no chromium on PATH (.ci/run installs it)")


def _url_of(proc: subprocess.Popen) -> str:
    """The URL line rths monitor prints at start (it prints it at once; pytest's timeout bounds a hang)."""
    for line in proc.stdout:
        if line.startswith("open http://"):
            return line.split()[1]
    raise AssertionError(f"rths monitor printed no URL: {proc.stderr.read()}")


def _status(url: str, method: str = "GET", headers: dict | None = None) -> int:
    req = urllib.request.Request(url, method=method, headers=headers or {}, data=b"" if method == "POST" else None)
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status
    except urllib.error.HTTPError as err:
        return err.code


def _state(url: str) -> dict:
    base, token = url.split("/?token=")
    with urllib.request.urlopen(f"{base}/api/state?token={token}", timeout=10) as r:
        return json.loads(r.read())


@pytest.fixture
def monitor(tmp_path):
    env = {"RTHS_MONITOR_FILE": str(tmp_path / "monitor.json")}
    proc = start("rths", "monitor", "--port", "0", env=env)
    try:
        yield _url_of(proc), env
    finally:
        _stop(proc)


@pytest.fixture
def browser():
    b = Chromium(CHROMIUM)
    try:
        yield b
    finally:
        b.close()


@needs_chromium
def test_token_is_required_for_every_request(monitor, browser):
    url, _ = monitor
    base, token = url.split("/?token=")
    for path in ("/", "/static/monitor.js", "/static/uPlot.iife.min.js", "/api/state", "/api/stream"):
        assert _status(base + path) == 401, path
        assert _status(f"{base}{path}?token={'0' * len(token)}") == 403, path
        assert _status(f"{base}{path}?token={token}") == 200, path
    assert _status(base + "/api/stop", "POST") == 401
    assert _status(base + "/api/stop", "POST", {"X-RTHS-Token": "x" * len(token)}) == 403
    # and in the browser: the page without its token shows the refusal, not the monitor
    browser.navigate(base + "/")
    assert "token required" in browser.evaluate("document.body.innerText")
    assert browser.evaluate("document.getElementById('stop')") is None


@needs_chromium
def test_page_follows_a_lockstep_run_and_its_stop_ramps_out(monitor, browser, tmp_path):
    url, env = monitor
    run = start("rths", "run", str(SINE), *LOCKSTEP, "--set", "target.duration_s=120",
                "--out", str(tmp_path / "runs"), env=env)
    try:
        deadline = time.monotonic() + 120
        while _state(url)["snapshot"].get("state") != "RUNNING":
            assert run.poll() is None, run.stderr.read()
            assert time.monotonic() < deadline, "the run never published RUNNING"
            time.sleep(0.2)
        browser.navigate(url, settle_s=2.0)
        texts = "['cycle', 'seq', '{}'].map((id) => document.getElementById(id).textContent)"
        first = browser.evaluate(texts.format("state"))
        time.sleep(1.5)
        second = browser.evaluate(texts.format("rate"))
        assert first[2] == "RUNNING"
        assert int(second[0]) > int(first[0]) > 0, (first, second)  # the cycle counter moves
        assert int(second[1]) > int(first[1]), (first, second)      # so do the updates
        numbers = browser.evaluate("document.getElementById('numbers').innerText")
        j2 = next(line for line in numbers.splitlines() if line.startswith("J2"))
        assert float(j2.split()[-1]) > 0.0, numbers                 # a running J2, not the dash
        shot = os.environ.get("RTHS_MONITOR_SCREENSHOT")
        if shot:
            browser.screenshot(Path(shot))
        print(f"page updates/s during the run: {second[2]}")
        browser.evaluate("document.getElementById('stop').click()")
        out, err = run.communicate(timeout=120)
    finally:
        _stop(run)
    assert "STOP sent" in browser.evaluate("document.getElementById('stopmsg').textContent")
    # the run's last publish carries its final state and why: the page shows them
    final = "document.getElementById('numbers').innerText"
    deadline = time.monotonic() + 20
    while "interrupted" not in browser.evaluate(final):
        assert time.monotonic() < deadline, browser.evaluate(final)
        time.sleep(0.2)
    assert re.search(r"final state\s+ABORT", browser.evaluate(final))
    metrics = json.loads(out)
    assert metrics["final_state"] == "ABORT" and metrics["abort_reason"] == "interrupted", metrics
    run_dir = Path(metrics["run_dir"])
    for name in ("config.toml", "run.json", "telemetry.bin", "telemetry.schema.json", "events.jsonl",
                 "metrics.json", "frames.bin"):
        assert (run_dir / name).exists(), name
    events = read_events(run_dir)
    stop = [e for e in events if e.get("kind") == "state" and e.get("state") == "ABORT"]
    assert stop and stop[0]["reason"] == "interrupted", events
    assert stop[0]["previous"] == "RUNNING"  # stopped mid-test, not after it ended
    tel = read_telemetry(run_dir)
    assert 0 < len(tel) < 120_000            # the test did not run to its end
    assert json.loads((run_dir / "run.json").read_text())["monitor"]["stop_requests"] == 1
    # the rig was released the graded way: hold, then stop (what Ctrl-C does)
    rig = [e.get("rig_state") for e in events if e.get("kind") == "rig_state"]
    assert rig[-1] == "OFF", rig


@needs_chromium
def test_finished_run_replays_with_a_time_slider(tmp_path, browser):
    runs = tmp_path / "runs"
    out = subprocess.run(
        [*start_args("rths"), "run", str(SINE), *LOCKSTEP, "--set", "target.duration_s=3", "--out", str(runs)],
        capture_output=True, text=True, timeout=120, env={**os.environ, "RTHS_MONITOR": "0"})
    assert out.returncode == 0, out.stderr
    run_dir = json.loads(out.stdout)["run_dir"]
    proc = start("rths", "monitor", run_dir, "--port", "0")
    try:
        url = _url_of(proc)
        browser.navigate(url, settle_s=2.0)
        end = browser.evaluate("document.getElementById('tnow').textContent")
        assert browser.evaluate("document.getElementById('stop').disabled") is True
        browser.evaluate("const s = document.getElementById('slider'); s.value = 1.0; "
                         "s.dispatchEvent(new Event('input'))")
        time.sleep(1.0)
        at_one = browser.evaluate("document.getElementById('tnow').textContent")
        state = browser.evaluate("document.getElementById('state').textContent")
        base, token = url.split("/?token=")
        assert _status(base + "/api/stop", "POST", {"X-RTHS-Token": token}) == 409
    finally:
        _stop(proc)
    assert float(end) > 3.0 and float(at_one) == pytest.approx(1.0), (end, at_one)
    assert state == "RAMP_IN" or state == "RUNNING", state  # 1 s in: ramp-in is 0.5 s, so RUNNING


@needs_chromium
def test_page_follows_consecutive_tests_each_as_its_own_run(monitor, browser, tmp_path):
    """What a demo does (its cases one after another, each with its own publisher): the page shows
    each test by name and starts its plots afresh, from the new test's first samples."""
    url, env = monitor
    browser.navigate(url, settle_s=2.0)
    seen = []
    for name in ("first test", "second test"):
        out = subprocess.run([*start_args("rths"), "run", str(SINE), *LOCKSTEP, "--set", "target.duration_s=4",
                              "--set", f"test.name={name}", "--out", str(tmp_path / "runs")],
                             capture_output=True, text=True, timeout=180, env={**os.environ, **env})
        assert out.returncode == 0, out.stderr
        deadline = time.monotonic() + 20
        while not browser.evaluate("document.getElementById('title').textContent").startswith(name):
            assert time.monotonic() < deadline, browser.evaluate("document.getElementById('title').textContent")
            time.sleep(0.2)
        time.sleep(1.0)  # the last events drawn
        seen.append(browser.evaluate("window.rthsStats()"))
    first, second = seen
    assert second["run_id"] == first["run_id"] + 1
    # the second window holds the second test only: from its start (ramp-in from t = 0), not 4 s + later
    assert second["window_t_s"][0] < 0.1 and first["window_t_s"][1] > 3.5, seen
    assert "DONE" in browser.evaluate("document.getElementById('numbers').innerText")


def start_args(name: str) -> list[str]:
    from tests.conftest import program

    return program(name)

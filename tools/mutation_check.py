#!/usr/bin/env python3
"""Targeted mutation check: break one safeguard or equation line at a time, run the tests that
should catch it, restore the file, and print which test caught each break.

Each entry of ``MUTANTS`` is (name, file, original text, broken text, tests). The original text must
occur exactly once in the file (the script refuses to run otherwise, so an edit that moved the line
is noticed). The tests run with ``RTHS_JIT=0`` so that the numpy code in ``osi.py`` is what runs
(the compiled kernels are checked against it by ``tests/unit/test_jit_kernels.py``; the ``kernel:``
entries mutate the kernel and run that test with compilation on).

    python tools/mutation_check.py [--only NAME ...] [--list] [--markdown]

The unmutated tree must pass every test list first. A mutant is *killed* when pytest fails (``-x``: at
the first failing test, which is reported); it *survives* when every test passes. The file is restored
in a ``finally`` even on Ctrl-C. Takes 10-40 minutes on the project's VM (each surviving mutant runs its
whole test list).
"""
from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OSI = "controller/compensation/osi.py"
KERNELS = "controller/compensation/_osi_kernels.py"
LOOP = "controller/runtime/loop.py"
EQUATIONS = "tests/unit/test_osi_equations.py"  # first: the fast, targeted tests
UNIT = "tests/unit/test_compensation_osi.py"
CONTRACT = "tests/contract/test_compensators.py"
OSI_TESTS = (EQUATIONS, UNIT, CONTRACT)
JIT_TESTS = ("tests/unit/test_jit_kernels.py",)
STALE_TESTS = ("tests/integration/test_ride_through.py::"
               "test_osi_gets_two_repeated_samples_as_they_are_and_longer_runs_as_missing",)

# (name, file, original, broken, tests)
MUTANTS: list[tuple[str, str, str, str, tuple[str, ...]]] = [
    ("normalization off", OSI, "        phi /= s_norm\n        y /= s_norm\n", "", OSI_TESTS),
    ("normalization by the full norm of phi", OSI, "        vgrp = phi_win[:, 1]\n",
     "        vgrp = phi_win.reshape(-1)\n", OSI_TESTS),
    ("regressor scaling of v (no K*dt)", OSI, "        self._vscale = self._K * self.dt_s / self._A",
     "        self._vscale = 1.0 / self._A", OSI_TESTS),
    ("velocity gate off", OSI, "        if vmax < p.gate_vel_m_per_s or self._peak_m < p.gate_disp_m:",
     "        if self._peak_m < p.gate_disp_m:", OSI_TESTS),
    ("displacement gate off", OSI, "        if vmax < p.gate_vel_m_per_s or self._peak_m < p.gate_disp_m:",
     "        if vmax < p.gate_vel_m_per_s:", OSI_TESTS),
    ("theta_max check off", OSI, "float(np.max(np.abs(theta))) <= p.theta_max)", "True)", OSI_TESTS),
    ("stale feedback never missing", LOOP,
     "            missing = self._stale_is_missing and self._stale_run > self._stale_passed",
     "            missing = False", STALE_TESTS),
    ("NaN pause off", OSI, "            self._skip_until = n + self._D + self._nu * K + 1",
     "            self._skip_until = n", OSI_TESTS),
    ("P symmetrization off", OSI, "        np.add(P, P.T, out=tmp)\n        np.multiply(tmp, 0.5, out=P)\n",
     "", OSI_TESTS),
    ("trace ratchet off", OSI, "        if tr > self._trace_max and tr > tr_old:", "        if False:", OSI_TESTS),
    ("P(0) split off (p0*I)", OSI, "        diag[:] = self.params.p0 * self.params.p0_ar_ratio",
     "        diag[:] = self.params.p0", OSI_TESTS),
    ("relative bound on delta_u off", OSI, "        bound = min(p.du_max_m, self._du_vel * self._vpeak)",
     "        bound = p.du_max_m", OSI_TESTS),
    ("absolute bound on delta_u off", OSI, "        bound = min(p.du_max_m, self._du_vel * self._vpeak)",
     "        bound = self._du_vel * self._vpeak", OSI_TESTS),
    ("rms health check off", OSI, "                if math.sqrt(self._ms_e) > thr:",
     "                if False:", OSI_TESTS),
    ("no limit on re-engagements", OSI, "and self._fallbacks <= p.max_reengage and", "and", OSI_TESTS),
    ("fallback ramp -> step", OSI, "            self._gain = max(0.0, self._gain - self._ramp_step)",
     "            self._gain = 0.0", OSI_TESTS),
    ("history holds the model delta_u, not the applied one", OSI,
     "        row0, row1, row2 = -du / self._A,", "        row0, row1, row2 = -du_model / self._A,", OSI_TESTS),
    ("regression target without delta_u(n-D)", OSI, "        y = -hist[pos - D, 0] + e / self._A",
     "        y = e / self._A", OSI_TESTS),
    ("regressor paired at n instead of n-D", OSI,
     "        phi_win = hist[pos - D - nu * K: pos - D - K + 1: K]",
     "        phi_win = hist[pos - nu * K: pos - K + 1: K]", OSI_TESTS),
    ("Eq. 4 blend off", OSI, "            self._theta_blend += self._dtheta\n", "", OSI_TESTS),
    ("non-finite delta_u not caught", OSI, "        if not math.isfinite(du_model):\n            du_model = 0.0\n",
     "        if False:\n            du_model = 0.0\n", OSI_TESTS),
    ("non-finite output not caught", OSI, "        return out if math.isfinite(out) else u_c", "        return out",
     OSI_TESTS),
    ("forgetting factor ignored", OSI, "        P /= self._lam\n", "", OSI_TESTS),
    ("kernel: normalization ignored", KERNELS, "    s_norm = math.sqrt(s2 + floor2) if normalize else 1.0",
     "    s_norm = math.sqrt(s2 + floor2)", JIT_TESTS),
    ("kernel: trace ratchet off", KERNELS, "    if tr > trace_max and tr > tr_old:", "    if False:", JIT_TESTS),
]


def _first_failure(output: str) -> str:
    m = re.search(r"^FAILED (\S+)", output, re.M) or re.search(r"^ERROR (\S+)", output, re.M)
    return m.group(1) if m else "(pytest failed; see output)"


def run_one(name: str, rel: str, original: str, broken: str, tests: tuple[str, ...]) -> dict:
    path = ROOT / rel
    text = path.read_text()
    if text.count(original) != 1:
        raise SystemExit(f"{name}: expected the original text exactly once in {rel}, found "
                         f"{text.count(original)}: {original!r}")
    env = dict(os.environ)
    env["RTHS_JIT"] = "1" if tests == JIT_TESTS else "0"
    t0 = time.monotonic()
    try:
        path.write_text(text.replace(original, broken))
        proc = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests],
                              cwd=ROOT, env=env, capture_output=True, text=True)
    finally:
        path.write_text(text)
    out = proc.stdout + proc.stderr
    return {"name": name, "file": rel, "killed": proc.returncode != 0,
            "caught_by": _first_failure(out) if proc.returncode != 0 else "",
            "seconds": time.monotonic() - t0}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", nargs="*", help="run only the mutants whose name contains one of these")
    parser.add_argument("--list", action="store_true", help="list the mutants and exit")
    parser.add_argument("--markdown", action="store_true", help="print the table as markdown")
    args = parser.parse_args(argv)
    todo = [m for m in MUTANTS if not args.only or any(s in m[0] for s in args.only)]
    if args.list:
        for m in todo:
            print(f"{m[0]:55s} {m[1]}")
        return 0
    # the unmutated tree must pass every test list, or a "killed" mutant means nothing
    for tests in dict.fromkeys(m[4] for m in todo):
        env = dict(os.environ, RTHS_JIT="1" if tests == JIT_TESTS else "0")
        proc = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests],
                              cwd=ROOT, env=env, capture_output=True, text=True)
        if proc.returncode != 0:
            raise SystemExit(f"the unmutated tree fails {' '.join(tests)}: {_first_failure(proc.stdout)}")
    rows = []
    for m in todo:
        r = run_one(*m)
        rows.append(r)
        print(f"{'KILLED ' if r['killed'] else 'SURVIVED'} {r['name']:55s} {r['caught_by']} ({r['seconds']:.0f} s)",
              file=sys.stderr, flush=True)
    killed = sum(r["killed"] for r in rows)
    if args.markdown:
        print("| mutant | file | result | first test that failed |")
        print("|---|---|---|---|")
        for r in rows:
            print(f"| {r['name']} | `{r['file']}` | {'killed' if r['killed'] else '**survived**'} | "
                  f"{('`' + r['caught_by'] + '`') if r['killed'] else '—'} |")
    print(f"\n{killed} of {len(rows)} mutants killed")
    return 0 if killed == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())

"""CPU cost of `hil demo --headless`: CPU-seconds per wall second, in total and per process.

The demo is two long-lived processes: the demo itself (virtual car at 1 kHz
+ the vehicle agent at 200 Hz + its Zenoh link) and the ground station
recording MCAP and Rerun (~1,200 msg/s); short `ground-station cmd`
processes come and go. Each run polls the process tree every 0.25 s
(psutil: user + system time per pid) and reports

- whole run: every process's CPU time (getrusage of the reaped children,
  exact) over the wall time from start to exit (imports, report included);
- steady window: from 4 s after the ground station started until 1 s
  before it ended (the manoeuvre and the recording), per process.

--load N starts N CPU-bound processes (`while True: pass`, not niced) for
the whole run, to check the demo still meets the paper's table on a busy
2-core machine (--runs 5 --load 2: the issue's 5-of-5 check). --tree DIR
runs another checkout (e.g. `git archive 1cf9f7f | tar -x -C DIR`) through
the same venv (PYTHONPATH=DIR), for a side-by-side baseline.

    python bench/bench_demo_cpu.py [--runs 3] [--load 0] [--manoeuvre circle] [--hold 5] [--tree DIR]
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil

REPO = Path(__file__).resolve().parents[1]


def kind(cmdline: list[str]) -> str:
    s = " ".join(cmdline)
    if "ground_station.cli cmd" in s:
        return "gs-cmd"
    if "ground_station.cli" in s:
        return "ground-station"
    if "while True" in s:
        return "load"
    return "demo"


def demo_cmd(a, out_dir: str) -> tuple[list[str], dict]:
    """The demo's command line and environment (--tree: that checkout first on PYTHONPATH)."""
    env = dict(os.environ)
    if a.tree:
        env["PYTHONPATH"] = str(Path(a.tree).resolve())
    return [sys.executable, "-m", "hil.cli", "demo", "--headless", "--manoeuvre", a.manoeuvre, "--hold", str(a.hold),
            "--out", out_dir], env


def run_once(a, out_dir: str) -> dict:
    cmd, env = demo_cmd(a, out_dir)
    burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(a.load)]
    load0 = os.getloadavg()[0]
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    p = psutil.Popen(cmd, cwd=a.tree or REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    samples: dict[int, list[tuple[float, float, str]]] = {}
    try:
        while p.poll() is None:
            try:
                procs = [p] + p.children(recursive=True)
            except psutil.Error:
                procs = [p]
            now = time.monotonic() - t0
            for q in procs:
                try:
                    ct = q.cpu_times()
                    samples.setdefault(q.pid, []).append((now, ct.user + ct.system, kind(q.cmdline())))
                except psutil.Error:
                    pass
            time.sleep(0.25)
        out = p.stdout.read()
    finally:
        for b in burners:
            b.kill()
            b.wait()
    wall = time.monotonic() - t0
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    burn_cpu = 0.0  # the burners are reaped children too: take them out of the total
    total_cpu = (ru1.ru_utime + ru1.ru_stime) - (ru0.ru_utime + ru0.ru_stime)
    gs = [s for s in samples.values() if s[0][2] == "ground-station"]
    res: dict = {"wall_s": wall, "rc": p.returncode, "load_avg_start": load0, "load_avg_end": os.getloadavg()[0]}
    if gs:
        g = max(gs, key=len)
        w0, w1 = g[0][0] + 4.0, g[-1][0] - 1.0
        res["window_s"] = w1 - w0
        per: dict[str, float] = {}
        for s in samples.values():
            inside = [(t, c) for t, c, _ in s if w0 <= t <= w1]
            if len(inside) >= 2:
                per[s[0][2]] = per.get(s[0][2], 0.0) + (inside[-1][1] - inside[0][1]) / (w1 - w0)
        res["window_cpu_per_s"] = per
        res["window_total"] = sum(v for k, v in per.items() if k != "load")
    if a.load:
        burn_cpu = sum(max(c for _, c, _ in s) for s in samples.values() if s[0][2] == "load")
    res["whole_run_cpu_per_s"] = (total_cpu - burn_cpu) / wall if not a.load else None
    by_kind: dict[str, float] = {}  # CPU-s per kind over the whole run, from the last 0.25 s sample of each pid
    for s in samples.values():
        by_kind[s[0][2]] = by_kind.get(s[0][2], 0.0) + s[-1][1]
    res["whole_run_cpu_s_by_kind"] = by_kind
    res["table_ok"] = None
    res["output_tail"] = out.strip().splitlines()[-14:]
    try:
        from ground_station import metrics
        from ground_station.report import report

        _, tab = report(os.path.join(out_dir, "run.mcap"))
        res["misses"] = metrics.meets_paper(tab, a.manoeuvre)
        res["table_ok"] = res["misses"] == []
    except Exception as e:  # a failed run has no usable log
        res["misses"] = [f"no table: {type(e).__name__}: {e}"]
        res["table_ok"] = False
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--load", type=int, default=0, help="CPU-bound processes beside the demo")
    ap.add_argument("--manoeuvre", default="circle", choices=("circle", "figure-eight"))
    ap.add_argument("--hold", type=float, default=5.0)
    ap.add_argument("--tree", default="", help="run this checkout instead (PYTHONPATH, same venv)")
    ap.add_argument("--json", action="store_true", help="one JSON line per run")
    a = ap.parse_args()
    print(f"hil demo --headless --manoeuvre {a.manoeuvre} --hold {a.hold}, {a.runs} runs, {a.load} CPU-bound "
          f"processes beside it, tree {a.tree or REPO}; {os.cpu_count()} cores")
    rows = []
    for i in range(a.runs):
        with tempfile.TemporaryDirectory() as d:
            r = run_once(a, d)
        rows.append(r)
        per = r.get("window_cpu_per_s", {})
        print(f"run {i + 1}: rc {r['rc']}, wall {r['wall_s']:.1f} s, whole run "
              + (f"{r['whole_run_cpu_per_s']:.3f}" if r["whole_run_cpu_per_s"] is not None else "-")
              + f" CPU-s/s; window {r.get('window_s', 0):.1f} s: total {r.get('window_total', float('nan')):.3f}, "
              + ", ".join(f"{k} {v:.3f}" for k, v in sorted(per.items()))
              + f"; paper's table {'met' if r['table_ok'] else 'MISSED ' + str(r['misses'])}"
              + "; whole-run CPU-s by process (sampled): "
              + ", ".join(f"{k} {v:.2f}" for k, v in sorted(r["whole_run_cpu_s_by_kind"].items()))
              + f"; load avg {r['load_avg_start']:.2f} -> {r['load_avg_end']:.2f}")
        if a.json:
            print(json.dumps(r))
        if r["rc"] != 0:
            print("\n".join("   " + s for s in r["output_tail"]))
    ok = [r for r in rows if r["rc"] == 0]
    if ok:
        def med(f):
            vals = [f(r) for r in ok if f(r) is not None]
            return statistics.median(vals) if vals else float("nan")
        print(f"median of {len(ok)}: whole run {med(lambda r: r['whole_run_cpu_per_s']):.3f} CPU-s/s; window total "
              f"{med(lambda r: r.get('window_total')):.3f}, demo {med(lambda r: r['window_cpu_per_s'].get('demo')):.3f}, "
              f"ground-station {med(lambda r: r['window_cpu_per_s'].get('ground-station')):.3f}")
    print(f"paper's table met in {sum(1 for r in rows if r['table_ok'])} of {len(rows)} runs")


if __name__ == "__main__":
    main()

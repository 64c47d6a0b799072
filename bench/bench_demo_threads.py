"""Per-thread CPU and wake-ups of `hil demo --headless`'s two long-lived processes.

bench_demo_cpu.py says how much each process costs; this says which thread
and how often it wakes. One run: start the demo, wait until the ground
station has run `--settle` seconds (the manoeuvre is flying by then), read
/proc/<pid>/task/<tid>/{stat,status} of the demo and the ground station,
wait `--window` seconds, read again. Per thread: CPU (utime + stime) per
wall second and context switches per second (voluntary = the thread
blocked or slept: its wake-ups; involuntary = preempted). Thread names
come from `py-spy dump` (Python threads carry their threading name there;
the OS name of a Python thread is just "python") and fall back to the OS
name (Zenoh's rx-/tx-/net- threads, Rerun's, zstd's).

--record DIR also runs `py-spy record --format raw` on both processes over
the same window (GIL-holding samples only, unless --idle): collapsed stacks
to grep, e.g. `sort -t' ' -k2 -n -r DIR/demo.txt | head`. py-spy's own
sampling perturbs the CPU numbers, so do not take both from one run.

    python bench/bench_demo_threads.py [--runs 1] [--settle 5] [--window 8] [--tree DIR] [--record DIR]
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil

from bench_demo_cpu import REPO, demo_cmd
TICK = os.sysconf("SC_CLK_TCK")


def read_threads(pid: int) -> dict[int, tuple[str, float, int, int]]:
    """tid -> (OS name, CPU seconds, voluntary, involuntary context switches)."""
    out = {}
    base = f"/proc/{pid}/task"
    for tid in os.listdir(base):
        try:
            with open(f"{base}/{tid}/stat") as f:
                st = f.read()
            with open(f"{base}/{tid}/status") as f:
                status = f.read()
        except OSError:
            continue
        name = st[st.index("(") + 1:st.rindex(")")]
        fields = st[st.rindex(")") + 2:].split()
        cpu = (int(fields[11]) + int(fields[12])) / TICK
        vol = int(re.search(r"^voluntary_ctxt_switches:\s+(\d+)", status, re.M).group(1))
        inv = int(re.search(r"^nonvoluntary_ctxt_switches:\s+(\d+)", status, re.M).group(1))
        out[int(tid)] = (name, cpu, vol, inv)
    return out


def py_names(pid: int) -> dict[int, str]:
    """tid -> Python thread name, from py-spy dump (empty if py-spy is missing or refused)."""
    spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    try:
        r = subprocess.run([spy, "dump", "--pid", str(pid)], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired):
        return {}
    return {int(t): n for t, n in re.findall(r'^Thread (\d+) \([a-z]+\): "([^"]*)"', r.stdout, re.M)}


def label(name: str) -> str:
    """Fold per-instance suffixes so runs compare: 'gs-drain drift/car0/telemetry/*' stays, 'rx-1' -> 'rx-*'."""
    return re.sub(r"-\d+$", "-*", name) if re.match(r"^(rx|tx|net|acc|app)-\d+$", name) else name


def run_once(a, out_dir: str) -> dict:
    cmd, env = demo_cmd(a, out_dir)
    load0 = os.getloadavg()[0]
    p = psutil.Popen(cmd, cwd=a.tree or REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    res: dict = {"load_avg_start": load0}
    try:
        gs = None
        t_end = time.monotonic() + 60
        while gs is None and time.monotonic() < t_end and p.poll() is None:
            for c in p.children():
                try:
                    s = " ".join(c.cmdline())
                except psutil.Error:
                    continue
                if "ground_station.cli" in s and " cmd " not in s:
                    gs = c
            time.sleep(0.1)
        if gs is None:
            raise RuntimeError("no ground station appeared")
        time.sleep(a.settle)
        pids = {"demo": p.pid, "ground-station": gs.pid}
        names = {k: py_names(pid) for k, pid in pids.items()} if a.names else {}
        recs = []
        if a.record:
            Path(a.record).mkdir(parents=True, exist_ok=True)
            spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
            for k, pid in pids.items():
                recs.append(subprocess.Popen(
                    [spy, "record", "--pid", str(pid), "--duration", str(int(a.window)), "--format", "raw",
                     "--threads", "--rate", "200", *(["--idle"] if a.idle else []), *(["--native"] if a.native else []),
                     "-o", str(Path(a.record) / f"{k}.txt")], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        t0 = time.monotonic()
        before = {k: read_threads(pid) for k, pid in pids.items()}
        time.sleep(a.window)
        after = {k: read_threads(pid) for k, pid in pids.items()}
        wall = time.monotonic() - t0
        for r in recs:
            r.wait(timeout=60)
        rows = []
        for k in pids:
            for tid, (osname, cpu1, vol1, inv1) in after[k].items():
                if tid not in before[k]:
                    continue
                _, cpu0, vol0, inv0 = before[k][tid]
                nm = names.get(k, {}).get(tid) or label(osname)
                rows.append((k, nm, tid, (cpu1 - cpu0) / wall, (vol1 - vol0) / wall, (inv1 - inv0) / wall))
        res["rows"] = rows
        res["wall"] = wall
        res["load_avg_end"] = os.getloadavg()[0]
        p.communicate(timeout=120)
        res["rc"] = p.returncode
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--settle", type=float, default=5.0, help="seconds after the ground station started")
    ap.add_argument("--window", type=float, default=8.0)
    ap.add_argument("--manoeuvre", default="circle", choices=("circle", "figure-eight"))
    ap.add_argument("--hold", type=float, default=5.0)
    ap.add_argument("--tree", default="", help="run this checkout instead (PYTHONPATH, same venv)")
    ap.add_argument("--no-names", dest="names", action="store_false", help="skip py-spy dump")
    ap.add_argument("--record", default="", help="py-spy record both processes into this directory")
    ap.add_argument("--idle", action="store_true", help="with --record: idle samples too")
    ap.add_argument("--native", action="store_true", help="with --record: native frames too")
    a = ap.parse_args()
    print(f"hil demo --headless --manoeuvre {a.manoeuvre} --hold {a.hold}; window {a.window} s from "
          f"{a.settle} s after the ground station started; tree {a.tree or REPO}")
    for i in range(a.runs):
        with tempfile.TemporaryDirectory() as d:
            r = run_once(a, d)
        print(f"run {i + 1}: rc {r['rc']}, load avg {r['load_avg_start']:.2f} -> {r['load_avg_end']:.2f}")
        print(f"  {'process':15s} {'thread':40s} {'CPU':>6s} {'vol/s':>7s} {'invol/s':>7s}")
        for proc in ("demo", "ground-station"):
            rows = sorted((x for x in r["rows"] if x[0] == proc), key=lambda x: -x[3])
            agg: dict[str, list[float]] = {}
            for _, nm, _, cpu, vol, inv in rows:
                s = agg.setdefault(nm, [0.0, 0.0, 0.0, 0])
                s[0] += cpu
                s[1] += vol
                s[2] += inv
                s[3] += 1
            for nm, (cpu, vol, inv, n) in sorted(agg.items(), key=lambda kv: -kv[1][0]):
                if cpu < 0.001 and vol < 1:
                    continue
                print(f"  {proc:15s} {(nm + (f' (x{n})' if n > 1 else ''))[:40]:40s} {cpu:6.3f} {vol:7.0f} {inv:7.0f}")
            tot = [sum(x[k] for x in rows) for k in (3, 4, 5)]
            print(f"  {proc:15s} {'TOTAL':40s} {tot[0]:6.3f} {tot[1]:7.0f} {tot[2]:7.0f}")


if __name__ == "__main__":
    main()

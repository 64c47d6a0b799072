"""hil sweep on Ray: throughput with 1 and 2 workers, and the per-task overhead against the same run in-process.

Usage: python bench/bench_sweep.py [--runs 6] [--repeats 5] [--hold 1.5] [--runner run|sim]

One local Ray with 2 CPUs (hil.sweep.runner.connect, the code path of `hil sweep`), both workers warmed
(they have imported the project and flown one run). Then, per repeat, four batches of the same N runs
back to back, so all four see the same machine load:
  in-process  hil.sweep.worker.execute called N times in one plain process (no Ray in it);
  ray-1       N Ray tasks, one in flight at a time (one worker busy; includes the driver's round trip
              between tasks, so it is the pessimistic 1-worker figure);
  ray-2       N Ray tasks, 4 in flight (both workers busy);
  plain-2     the control: the N runs on 2 plain processes (multiprocessing.Pool(2), no Ray).
Reported: medians over the repeats of the per-repeat ratios -- throughput ray-2 / ray-1 (goal >= 1.6x
on 2 cores) and the overhead ray-1 / in-process - 1 (goal <= 10 %) -- the seconds per run, and the cold
start (Ray up and both workers' first task). Wall time on a shared machine measures the other users as
much as us, so CPU time is reported too, which load hardly changes: per run inside the task
(time.process_time in the worker vs in this process), and of every process of the campaign (this
process and all its descendants: the driver, Ray's daemons and workers, from /proc). From those, Ray's
CPU overhead per run, and the 2-worker ceiling on two idle cores: 2 x task CPU / all CPU per run with
two workers busy. As a control, each repeat also runs the same batch on 2 plain processes
(multiprocessing, no Ray): what the machine gives a second process running this workload at that
moment, against which ray-2 / ray-1 is to be read. The load average is printed alongside.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import statistics
import sys
import time

from hil.sweep import runner, worker
from hil.sweep.spec import SweepSpec, parse_range


_TICK = os.sysconf("SC_CLK_TCK")


def tree_cpu(root: int | None = None) -> float:
    """CPU seconds (user + system) of this process and all its descendants: the driver, and a local Ray's
    daemons and workers (started by it). Read from /proc, so no extra dependency; Linux only."""
    root = root or os.getpid()
    info = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                rest = f.read().rpartition(")")[2].split()
        except OSError:
            continue
        info[int(d)] = (int(rest[1]), (int(rest[11]) + int(rest[12])) / _TICK)  # ppid, utime + stime
    kids: dict[int, list[int]] = {}
    for pid, (ppid, _) in info.items():
        kids.setdefault(ppid, []).append(pid)
    total, todo = 0.0, [root]
    while todo:
        pid = todo.pop()
        total += info.get(pid, (0, 0.0))[1]
        todo.extend(kids.get(pid, ()))
    return total


def specs(n: int, hold: float, runner_name: str, offset: int = 0) -> list[dict]:
    sw = SweepSpec("circle", (parse_range("mu=0.9:1.0"), parse_range("C_alpha=45:50")), samples=offset + n,
                   hold_s=hold, runner=runner_name)
    return [r.to_dict() for r in sw.runs()[offset:]]


def _batch(batch: list[dict]) -> tuple[float, float]:
    """In the baseline process: (wall, CPU) seconds per run."""
    t0, c0 = time.perf_counter(), time.process_time()
    for s in batch:
        worker.execute(s, keep="none")
    return (time.perf_counter() - t0) / len(batch), (time.process_time() - c0) / len(batch)


def _one(spec: dict) -> None:
    worker.execute(spec, keep="none")


def plain_two(pool2, batch: list[dict]) -> float:
    """The control: the same runs on 2 plain processes (multiprocessing, no Ray), wall seconds per run."""
    t0 = time.perf_counter()
    pool2.map(_one, batch, chunksize=1)
    return (time.perf_counter() - t0) / len(batch)


def in_process(pool, batch: list[dict]) -> tuple[float, float, float]:
    """(wall, CPU in the run's process, CPU of the whole process tree incl. an idle local Ray) seconds per run.

    The baseline process is a plain child started before Ray (no Ray in it: the driver's own Ray threads
    would be billed to the runs)."""
    k0 = tree_cpu()
    wall, cpu = pool.apply(_batch, (batch,))
    return wall, cpu, (tree_cpu() - k0) / len(batch)


def on_ray(batch: list[dict], in_flight: int) -> tuple[float, float, float]:
    """(wall seconds per run, median CPU seconds per task inside the worker, CPU of the whole tree per run)."""
    done = []
    t0, k0 = time.perf_counter(), tree_cpu()
    lost = runner.run_tasks(batch, "none", lambda s, r: done.append(r), in_flight=in_flight)
    n = len(batch)
    per, tree = (time.perf_counter() - t0) / n, (tree_cpu() - k0) / n
    assert not lost and len(done) == n, lost
    assert all(not r["error"] for r in done), [r["error"] for r in done]
    return per, statistics.median(r["cpu_s"] for r in done), tree


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=6, help="runs per batch")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--hold", type=float, default=1.5, help="hold phase [s] of each circle")
    ap.add_argument("--runner", choices=["run", "sim"], default="run")
    a = ap.parse_args(argv)
    print(f"command: python bench/bench_sweep.py --runs {a.runs} --repeats {a.repeats} --hold {a.hold} "
          f"--runner {a.runner}")
    print(f"load before: {os.getloadavg()}")
    batch = specs(a.runs, a.hold, a.runner)
    warm = specs(4, a.hold, a.runner, offset=a.runs)
    pool = multiprocessing.get_context("spawn").Pool(1)
    pool2 = multiprocessing.get_context("spawn").Pool(2)
    pool2.map(_one, warm[:2], chunksize=1)
    in_process(pool, warm[:1])
    # Ray starts its workers 15 nice levels below the raylet; for a side-by-side comparison they run at this
    # process's priority (on a shared machine nice 19 vs the others' 10 would measure the scheduler, not Ray)
    os.environ.setdefault("RAY_worker_niceness", "0")
    t0 = time.perf_counter()
    cl = runner.connect(None, 2)
    res: dict[str, list[float]] = {k: [] for k in ("in-process", "ray-1", "ray-2", "cpu-in", "cpu-ray", "tree-in",
                                                   "tree-1", "tree-2", "plain-2")}
    try:
        runner.run_tasks(warm, "none", lambda s, r: None, in_flight=4)  # both workers import and fly once
        cold = time.perf_counter() - t0
        print(f"Ray: {cl.cpus} CPUs; up and both workers warm after {cold:.1f} s", flush=True)
        for k in range(a.repeats):
            w_in, c_in, t_in = in_process(pool, batch)
            w1, c_ray, t1 = on_ray(batch, 1)
            w2, _, t2 = on_ray(batch, 4)
            ms = plain_two(pool2, batch)
            for key, v in (("in-process", w_in), ("ray-1", w1), ("ray-2", w2), ("cpu-in", c_in), ("cpu-ray", c_ray),
                           ("tree-in", t_in), ("tree-1", t1), ("tree-2", t2), ("plain-2", ms)):
                res[key].append(v)
            print(f"  repeat {k + 1}: s/run in-process {w_in:.3f}, ray-1 {w1:.3f}, ray-2 {w2:.3f}; CPU s/run "
                  f"in-process {c_in:.3f}, in a task {c_ray:.3f}; all processes {t_in:.3f} / {t1:.3f} / {t2:.3f}; "
                  f"plain processes 2/1 {w_in / ms:.2f}x; load {os.getloadavg()[0]:.2f}", flush=True)
    finally:
        runner.disconnect()
        pool.terminate()
        pool2.terminate()
    med = {k: statistics.median(v) for k, v in res.items()}
    speedup = statistics.median(r1 / r2 for r1, r2 in zip(res["ray-1"], res["ray-2"]))
    overhead = statistics.median(r1 / ip - 1 for r1, ip in zip(res["ray-1"], res["in-process"]))
    print(f"load after: {os.getloadavg()}")
    print("| | s per run (median) | runs/min |")
    print("|---|---|---|")
    for k in ("in-process", "plain-2", "ray-1", "ray-2"):
        print(f"| {k} | {med[k]:.3f} | {60 / med[k]:.1f} |")
    print(f"throughput 2 workers / 1 worker: {speedup:.2f}x (median of per-repeat ratios; goal >= 1.6x)")
    plain = statistics.median(a / b for a, b in zip(res["in-process"], res["plain-2"]))
    print(f"control, the same runs on plain processes (multiprocessing, no Ray), 2 / 1: {plain:.2f}x")
    print(f"per-task overhead, 1 worker vs in-process: {overhead:+.1%} (median of per-repeat ratios; goal <= 10 %)")
    cpu_over = statistics.median(a / b - 1 for a, b in zip(res["tree-1"], res["tree-in"]))
    ceiling = statistics.median(2 * c / t for c, t in zip(res["cpu-ray"], res["tree-2"]))
    print(f"CPU per run: in-process {med['cpu-in']:.3f} s, inside a Ray task {med['cpu-ray']:.3f} s")
    print(f"CPU per run, every process of the campaign (driver + Ray daemons + workers): in-process "
          f"{med['tree-in']:.3f} s, ray-1 {med['tree-1']:.3f} s, ray-2 {med['tree-2']:.3f} s; Ray's CPU overhead "
          f"{cpu_over:+.1%}; 2-worker ceiling on 2 idle cores (2 x task CPU / all CPU per run) {ceiling:.2f}x")
    print(f"cold start (Ray up + both workers' first task): {cold:.1f} s")
    print(json.dumps({"median": med, "speedup_2_over_1": speedup, "overhead_1_vs_inprocess": overhead,
                      "plain_2_over_1": plain, "cpu_overhead": cpu_over, "ceiling_2_workers": ceiling, "cold_s": cold, "raw": res}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

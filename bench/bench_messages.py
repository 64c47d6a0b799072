"""Encode+decode cost per message and stream: msgspec Structs (now) beside the generated encoders (before).

The agent publishes 6 streams at 200 Hz (~1200 msg/s) on a shared 2-core
Jetson/laptop, the HIL log adds truth, pose and ~3200 CAN frames per
simulated second; this says what the wire format costs. "old" is
protocol/messages.py at git revision 1cf9f7f (the hand-written encoder
compiler, its fast text encoders and their memo table), imported beside
the current module (bench/_baseline.module_at); both encode the same
field values. Per-message medians over repeats, in microseconds; the ratio
is old / new (> 1: the new one is faster). Repeats alternate old and new,
so machine load hits both alike.

    python bench/bench_messages.py [--n 3000] [--repeats 7] [--rev 1cf9f7f]
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._baseline import module_at  # noqa: E402
from protocol import messages as new  # noqa: E402

STREAM_OF = {"drift.HilTruth": "truth", "drift.CanFrame": "frames", "drift.Command": "command"}
AGENT = ("state", "torque_cmd", "feedback", "safety", "can_stats", "event")


def stream_name(cls) -> str:
    return cls.stream or STREAM_OF[cls.schema_name]


def twin(old_mod, msg):
    """The same message as an instance of the old module's class (same field values)."""
    cls = old_mod.MESSAGE_TYPES[type(msg).schema_name]
    vals = {}
    for name in type(msg).__struct_fields__:
        v = getattr(msg, name)
        if isinstance(v, new.Ref):
            v = old_mod.Ref(v.u, v.beta, v.r)
        vals[name] = v
    return cls(**vals)


def per_message_us(fn, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n * 1e6


def side_by_side(cases: dict[str, tuple], n: int, repeats: int) -> dict[str, tuple[float, float]]:
    """name -> (old us, new us): medians over repeats, old and new interleaved in every repeat."""
    runs: dict[str, tuple[list, list]] = {k: ([], []) for k in cases}
    for _ in range(repeats):
        for k, (f_old, f_new) in cases.items():
            runs[k][0].append(per_message_us(f_old, n))
            runs[k][1].append(per_message_us(f_new, n))
    return {k: (statistics.median(o), statistics.median(w)) for k, (o, w) in runs.items()}


def state_before_estimator(mod):
    """A State as in the first periods (and every `hil sim` record): nine nulls, so the non-finite walk runs."""
    return mod.State(t_ns=5_000_000, seq=1, phase="accelerate", ref=mod.Ref(2.0, 0.0, 0.0), u=0.41, r=0.02,
                     beta_est=None, beta_std=None, beta_int=None, u_est=None, v_est=None, r_est=None, X=None,
                     Y=None, psi=None, safety_state="running")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=3000, help="messages per timed run")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--rev", default="1cf9f7f", help="git revision of the old protocol/messages.py")
    a = ap.parse_args()
    old = module_at(a.rev, "protocol/messages.py")
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores at start "
          f"(python {sys.version.split()[0]}, msgspec {__import__('msgspec').__version__})")
    samples = {stream_name(type(x)): x for x in new.example_messages().values()}
    samples["state(nulls)"] = state_before_estimator(new)
    cases: dict[str, tuple] = {}
    sizes = {}
    for name, msg in samples.items():
        o = twin(old, msg) if name != "state(nulls)" else state_before_estimator(old)
        ob, nb = o.encode(), msg.encode()
        ocls, ncls = type(o), type(msg)
        assert ocls.decode(ob) == o and ncls.decode(nb) == msg
        sizes[name] = (len(ob), len(nb))
        cases[f"{name} encode"] = (o.encode, msg.encode)
        cases[f"{name} decode"] = (lambda c=ocls, b=ob: c.decode(b), lambda c=ncls, b=nb: c.decode(b))
    fr = (123_456_789, 7, 0x00E, b"\xcd\xcc\x4c\x3e", "tx")
    cases["frames can_frame_json"] = (lambda: old.can_frame_json(*fr), lambda: new.can_frame_json(*fr))
    pose = (123_456_789, 3.1419, -1.2345, 0.5)
    cases["pose pose_in_frame_json"] = (lambda: old.pose_in_frame_json(*pose), lambda: new.pose_in_frame_json(*pose))
    res = side_by_side(cases, a.n, a.repeats)
    print(f"\n{'stream / operation':<30} {'old us':>8} {'new us':>8} {'old/new':>8}   bytes old/new"
          f"  (median of {a.repeats} x {a.n})")
    for k, (o, w) in res.items():
        s = sizes.get(k.split(" ")[0], ("", ""))
        print(f"{k:<30} {o:>8.2f} {w:>8.2f} {o / w:>8.2f}   {s[0]}/{s[1]}" if "encode" in k else
              f"{k:<30} {o:>8.2f} {w:>8.2f} {o / w:>8.2f}")
    both_o = sum(res[f"{s} encode"][0] + res[f"{s} decode"][0] for s in AGENT)
    both_n = sum(res[f"{s} encode"][1] + res[f"{s} decode"][1] for s in AGENT)
    print(f"\nagent's 6 streams, encode + decode once each: old {both_o:.2f} us, new {both_n:.2f} us "
          f"({both_o / both_n:.2f}x); at 200 Hz: old {both_o * 200 / 1e4:.3f} %, new {both_n * 200 / 1e4:.3f} % "
          f"of one core")
    print(f"load average {os.getloadavg()[0]:.2f} at the end")


if __name__ == "__main__":
    main()

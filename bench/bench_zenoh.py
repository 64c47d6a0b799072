"""Zenoh telemetry path on loopback: latency, recorder throughput, publish() cost.

Three measurements, each repeated (medians reported: the machine is a shared,
noisy 2-core VM):

1. latency: an agent process publishes State through AgentLink at 200 Hz and,
   beside it in the same run, puts a bare payload on another key at 200 Hz.
   This process records both: AgentLink.publish() -> recorder wrote the MCAP
   message (through the publisher thread, Zenoh, the subscriber callback, the
   receive queue, the validating decode and the write), and the bare Zenoh
   put -> subscriber callback (zenoh-python's z_pub/z_sub pattern, one way).
   Both ends stamp CLOCK_MONOTONIC, which is shared by processes on one host,
   so one-way latency needs no ping/pong.
2. throughput: a publisher process puts pre-encoded telemetry (state,
   torque_cmd, feedback in rotation, each with its own seq) at a fixed rate
   for a few seconds; this process records it with the real Recorder and
   McapLogWriter (no Rerun). A rate counts as sustained when nothing is lost
   (no seq gap, no drop in the receive queue) and the backlog is gone within
   0.5 s of the publisher stopping. The rate steps up until that fails. Run
   twice: with the publisher on CongestionControl.BLOCK (a CPU-starved sender
   slows down rather than dropping, so a loss is the recorder's), and on
   DROP as the agent publishes (Zenoh then drops in the sender when its two
   tx batches stay full for 1 ms, which a loaded 2-core VM provokes).
3. publish cost: AgentLink.publish() per call, 6 messages every 5 ms (the
   agent's load), with the publisher thread running and a subscriber
   connected: median and p99 in microseconds.

    python bench/bench_zenoh.py [--repeats 3] [--seconds 3] [--rates 5000,10000,...]
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import socket
import statistics
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from protocol import keys  # noqa: E402
from protocol import messages as m  # noqa: E402

BARE_KEY = "bench/bare"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    if not xs:
        return float("nan")
    i = min(len(xs) - 1, max(0, int(round(q / 100 * (len(xs) - 1)))))
    return xs[i]


def zcfg(listen=(), connect=()):
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    return c


def _state(t_ns: int) -> m.State:
    return m.State(t_ns=t_ns, seq=0, phase="hold", ref=m.Ref(2.1, -0.42, 2.3), u=2.08, r=2.29, beta_est=-0.41,
                   beta_std=0.03, beta_int=-0.39, u_est=2.07, v_est=-0.9, r_est=2.28, X=3.14, Y=-1.23, psi=12.3,
                   safety_state="armed")


# --- 1. latency ---------------------------------------------------------------

def _latency_agent(port: int, seconds: float, ready, go) -> None:
    import zenoh

    from vehicle_agent.telemetry import AgentLink, LinkConfig

    link = AgentLink(LinkConfig(vehicle_id="car0", listen=(f"tcp/127.0.0.1:{port}",)))
    bare = link.session.declare_publisher(BARE_KEY, express=False)
    ready.set()
    go.wait(30)
    period = 0.005
    t_next = time.monotonic()
    end = t_next + seconds
    while time.monotonic() < end:
        link.publish(_state(time.monotonic_ns()))
        bare.put(str(time.monotonic_ns()).encode())
        t_next += period
        time.sleep(max(0.0, t_next - time.monotonic()))
    time.sleep(0.3)
    bare.undeclare()
    link.close()
    del zenoh


def latency_once(seconds: float) -> tuple[list[float], list[float]]:
    import zenoh

    from ground_station.recorder import LogSink, Recorder, RecorderConfig
    from protocol.mcap_log import McapLogWriter

    port = free_port()
    ctx = mp.get_context("spawn")
    ready, go = ctx.Event(), ctx.Event()
    proc = ctx.Process(target=_latency_agent, args=(port, seconds, ready, go), daemon=True)
    proc.start()
    if not ready.wait(30):
        raise RuntimeError("agent process did not start")
    lat_rec: list[float] = []
    lat_bare: list[float] = []

    class TimedSink(LogSink):
        def handle(self, key, payload, rx_ns):
            super().handle(key, payload, rx_ns)
            if key.endswith("/state"):
                lat_rec.append((time.monotonic_ns() - m.State.decode(payload).t_ns) / 1e3)

    session = zenoh.open(zcfg(connect=[f"tcp/127.0.0.1:{port}"]))
    with tempfile.TemporaryDirectory() as d:
        sink = TimedSink(McapLogWriter(os.path.join(d, "lat.mcap")), None, out=lambda s: None)
        rec = Recorder(session, RecorderConfig(vehicle="car0", heartbeat_hz=10.0), sink, out=lambda s: None)
        sub = session.declare_subscriber(
            BARE_KEY, lambda s: lat_bare.append((time.monotonic_ns() - int(s.payload.to_bytes())) / 1e3))
        time.sleep(0.3)
        go.set()
        proc.join(seconds + 30)
        sub.undeclare()
        rec.stop()
    session.close()
    # the first 0.2 s include connection warm-up
    skip = int(0.2 / 0.005)
    return lat_rec[skip:], lat_bare[skip:]


# --- 2. throughput -----------------------------------------------------------

def _payload_templates() -> list[tuple[str, bytes]]:
    """Per key: the example message's JSON with t_ns and seq as %d placeholders."""
    ex = m.example_messages()
    out = []
    for name, stream in (("drift.State", "state"), ("drift.TorqueCmd", "torque_cmd"), ("drift.Feedback", "feedback")):
        d = ex[name].to_dict()
        d["t_ns"] = 111111111111
        d["seq"] = 222222222222
        s = json.dumps(d, separators=(",", ":")).replace("111111111111", "%d").replace("222222222222", "%d")
        out.append((keys.telemetry_key("car0", stream), s.encode()))
    return out


def _burst_publisher(port: int, rate: float, seconds: float, ready, go, result, congestion: str) -> None:
    import zenoh

    s = zenoh.open(zcfg(listen=[f"tcp/127.0.0.1:{port}"]))
    tpl = _payload_templates()
    cc = zenoh.CongestionControl.BLOCK if congestion == "block" else zenoh.CongestionControl.DROP
    pubs = [s.declare_publisher(k, congestion_control=cc) for k, _ in tpl]
    # wait for the recorder to subscribe
    ready.set()
    go.wait(30)
    n_keys = len(tpl)
    seqs = [0] * n_keys
    tick = 0.001
    per_tick = rate * tick
    sent = 0
    owed = 0.0
    t0 = time.monotonic()
    t_next = t0
    end = t0 + seconds
    while True:
        now = time.monotonic()
        if now >= end:
            break
        owed += per_tick
        k = int(owed)
        owed -= k
        for _ in range(k):
            i = sent % n_keys
            pubs[i].put(tpl[i][1] % (time.monotonic_ns(), seqs[i]))
            seqs[i] += 1
            sent += 1
        t_next += tick
        d = t_next - time.monotonic()
        if d > 0:
            time.sleep(d)
    elapsed = time.monotonic() - t0
    result.put((sent, elapsed))
    time.sleep(1.0)
    s.close()


def throughput_once(rate: float, seconds: float, congestion: str = "drop") -> dict:
    import zenoh

    from ground_station.recorder import LogSink, Recorder, RecorderConfig
    from protocol.mcap_log import McapLogWriter

    port = free_port()
    ctx = mp.get_context("spawn")
    ready, go, result = ctx.Event(), ctx.Event(), ctx.Queue()
    proc = ctx.Process(target=_burst_publisher, args=(port, rate, seconds, ready, go, result, congestion),
                       daemon=True)
    proc.start()
    if not ready.wait(30):
        raise RuntimeError("publisher process did not start")
    session = zenoh.open(zcfg(connect=[f"tcp/127.0.0.1:{port}"]))
    with tempfile.TemporaryDirectory() as d:
        sink = LogSink(McapLogWriter(os.path.join(d, "tp.mcap")), None, out=lambda s: None)
        rec = Recorder(session, RecorderConfig(vehicle="car0", heartbeat_hz=0.0, queue_size=200_000), sink,
                       out=lambda s: None)
        time.sleep(0.5)
        go.set()
        sent, elapsed = result.get(timeout=seconds + 30)
        t_end = time.monotonic()
        # drain: wait until everything sent has been handled (bounded)
        while rec.received < sent and time.monotonic() - t_end < 10:
            time.sleep(0.01)
        drain_s = time.monotonic() - t_end
        proc.join(10)
        summary = rec.stop()
    session.close()
    lost = summary["lost_total"]
    got = summary["received"]
    return {"rate": rate, "sent": sent, "achieved": sent / elapsed, "received": got, "lost": lost,
            "missing": sent - got, "gs_dropped": summary["gs_dropped_total"], "drain_s": drain_s,
            "ok": lost == 0 and got == sent and summary["gs_dropped_total"] == 0 and drain_s < 0.5}


# --- 3. publish cost ------------------------------------------------------------

def publish_cost_once(seconds: float) -> list[float]:
    import zenoh

    from vehicle_agent.telemetry import AgentLink, LinkConfig

    port = free_port()
    link = AgentLink(LinkConfig(vehicle_id="car0", listen=(f"tcp/127.0.0.1:{port}",)))
    sub_s = zenoh.open(zcfg(connect=[f"tcp/127.0.0.1:{port}"]))
    sub = sub_s.declare_subscriber(keys.telemetry_wildcard("car0"), lambda s: None)
    time.sleep(0.3)
    ex = m.example_messages()
    msgs = [_state(0), ex["drift.TorqueCmd"], ex["drift.Feedback"], ex["drift.Safety"], ex["drift.CanStats"],
            ex["drift.Event"]]
    costs: list[float] = []
    pc = time.perf_counter_ns
    t_next = time.monotonic()
    end = t_next + seconds
    while time.monotonic() < end:
        for msg in msgs:
            t0 = pc()
            link.publish(msg)
            costs.append((pc() - t0) / 1e3)
        t_next += 0.005
        time.sleep(max(0.0, t_next - time.monotonic()))
    st = link.stats()
    link.close()
    sub.undeclare()
    sub_s.close()
    if st["dropped_total"]:
        print(f"  (publish-cost run dropped {st['dropped_total']} messages)")
    return costs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=3.0, help="length of each latency / throughput run")
    ap.add_argument("--rates", default="10000,20000,30000,40000,50000,60000",
                    help="throughput rates to try, msg/s, ascending")
    ap.add_argument("--congestion", choices=("block", "drop", "both"), default="both",
                    help="throughput publisher's congestion control (block: a starved sender slows down instead "
                         "of dropping, so any loss is the recorder's; drop: as the agent publishes)")
    ap.add_argument("--skip", default="", help="comma list of sections to skip: latency,throughput,publish")
    a = ap.parse_args()
    skip = set(filter(None, a.skip.split(",")))
    print("command: python " + " ".join(sys.argv))
    if hasattr(os, "getloadavg"):
        print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores (numbers scale with it)")
    rows: list[tuple[str, str]] = []

    if "latency" not in skip:
        p50r, p99r, p50b, p99b = [], [], [], []
        for i in range(a.repeats):
            lr, lb = latency_once(a.seconds)
            p50r.append(pct(lr, 50)); p99r.append(pct(lr, 99))  # noqa: E702
            p50b.append(pct(lb, 50)); p99b.append(pct(lb, 99))  # noqa: E702
            print(f"  latency run {i + 1}: AgentLink->recorder p50 {p50r[-1]:.0f} us p99 {p99r[-1]:.0f} us "
                  f"({len(lr)} msgs); bare put->callback p50 {p50b[-1]:.0f} us p99 {p99b[-1]:.0f} us ({len(lb)})")
        rows.append(("latency AgentLink.publish -> MCAP write, p50 / p99",
                     f"{statistics.median(p50r):.0f} / {statistics.median(p99r):.0f} us"))
        rows.append(("latency bare Zenoh put -> subscriber callback, p50 / p99",
                     f"{statistics.median(p50b):.0f} / {statistics.median(p99b):.0f} us"))

    if "throughput" not in skip:
        rates = [float(r) for r in a.rates.split(",")]
        policies = ("block", "drop") if a.congestion == "both" else (a.congestion,)
        for policy in policies:
            best_per_repeat = []
            for i in range(a.repeats):
                best = 0.0
                for r in rates:
                    res = throughput_once(r, a.seconds, policy)
                    print(f"  throughput [{policy}] run {i + 1} @ {r:.0f}/s: achieved {res['achieved']:.0f}/s, "
                          f"received {res['received']}/{res['sent']}, lost {res['lost']}, gs-dropped "
                          f"{res['gs_dropped']}, drain {res['drain_s']:.2f} s -> {'OK' if res['ok'] else 'FAIL'}")
                    if not res["ok"]:
                        break
                    best = res["achieved"]
                best_per_repeat.append(best)
            what = ("publisher BLOCK: any loss is the recorder's" if policy == "block"
                    else "publisher DROP, as the agent: sender-side drops count too")
            rows.append((f"recorder sustained rate, zero loss ({what})",
                         f"{statistics.median(best_per_repeat):.0f} msg/s  (best per repeat: "
                         + ", ".join(f"{b:.0f}" for b in best_per_repeat) + ")"))

    if "publish" not in skip:
        med, p99 = [], []
        for _ in range(a.repeats):
            c = publish_cost_once(a.seconds)
            med.append(statistics.median(c))
            p99.append(pct(c, 99))
        rows.append(("AgentLink.publish() per call, median / p99",
                     f"{statistics.median(med):.2f} / {statistics.median(p99):.2f} us  ({a.repeats} runs)"))

    w = max(len(k) for k, _ in rows) if rows else 0
    print()
    print(f"{'measurement':<{w}}  value (median over {a.repeats} repeats)")
    for k, v in rows:
        print(f"{k:<{w}}  {v}")


if __name__ == "__main__":
    main()

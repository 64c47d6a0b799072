"""hil.plant_rt's truth publisher: only while someone subscribes; in hil demo, through the agent link."""
import socket

import zenoh

from hil.plant_rt import PlantSession
from protocol import keys, zenoh_rules
from protocol import messages as m
from waiting import wait_until


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _session(listen=(), connect=()) -> zenoh.Session:
    return zenoh.open(zenoh_rules.apply(zenoh.Config(), zenoh_rules.session_overrides(False, "peer", listen, connect)))


def _steps(ps: PlantSession, n: int) -> None:
    """n plant steps on the session's clock, without waiting for real time."""
    car = ps.rt.car
    ps.rt.catch_up(car.t + n * car.dt + 1e-9)


def test_truth_is_sent_only_while_subscribed_and_seq_counts_every_sample():
    port = free_port()
    ps = PlantSession(f"lockstep:truth-{port}", zenoh_listen=(f"tcp/127.0.0.1:{port}",))
    gs = _session(connect=(f"tcp/127.0.0.1:{port}",))
    try:
        assert ps.pub is not None and not ps.pub.matched
        _steps(ps, 50)  # 10 truth samples (200 Hz of a 1 kHz plant), nobody listening: none encoded
        assert ps._seq == 10
        got: list[bytes] = []
        sub = gs.declare_subscriber(keys.hil_truth_key("car0"), lambda s: got.append(s.payload.to_bytes()))
        assert wait_until(lambda: ps.pub.matched, 5)
        _steps(ps, 50)
        assert wait_until(lambda: len(got) >= 10, 5)
        seqs = [m.HilTruth.decode(p).seq for p in got]
        assert seqs == list(range(10, 20))  # the unsent samples are a gap, not renumbered away
        sub.undeclare()
        assert wait_until(lambda: not ps.pub.matched, 5)
    finally:
        gs.close()
        ps.close()


def test_truth_through_the_agent_links_forwarder_leaves_with_its_batches():
    """hil demo: the car's truth rides in the agent link's batches (its own seq, counted as forwarded)."""
    from vehicle_agent.telemetry import AgentLink, LinkConfig

    port = free_port()
    link = AgentLink(LinkConfig(vehicle_id="car0", listen=(f"tcp/127.0.0.1:{port}",)))
    gs = _session(connect=(f"tcp/127.0.0.1:{port}",))
    ps = None
    try:
        fwd = link.forwarder(keys.hil_truth_key("car0"))
        ps = PlantSession(f"lockstep:fwd-{port}", truth_pub=fwd)
        got: list[bytes] = []
        gs.declare_subscriber(keys.hil_truth_key("car0"), lambda s: got.append(s.payload.to_bytes()))
        assert wait_until(lambda: fwd.matched, 5)
        _steps(ps, 25)  # 5 truth samples; no telemetry published: they leave on the thread's 50 ms round
        assert wait_until(lambda: len(got) >= 5, 5)
        assert [m.HilTruth.decode(p).seq for p in got] == [0, 1, 2, 3, 4]
        st = link.stats()
        assert st["forwarded"] == {"hil/car0/truth": 5} and st["forward_dropped"] == {"hil/car0/truth": 0}
        assert st["published_total"] == 0  # forwarded messages are not telemetry
    finally:
        if ps is not None:
            ps.close()
        gs.close()
        link.close()

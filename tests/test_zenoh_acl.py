"""Access control of the secure Zenoh configs in deploy/zenoh/secure/, on loopback.

Two topologies, both loaded from the shipped config files with only the
endpoints and the password dictionary overridden:

- ``direct``: the car's agent (secure/agent.json5, peer) is the node that
  enforces authentication and the ACL; laptops connect to it.
- ``fleet``: a router (secure/router.json5, run as a Python session in router
  mode since zenohd is not needed for the check) enforces them; the car joins
  it with secure/agent-fleet.json5 as user "vehicle".

In both, the car declares a queryable on drift/car0/cmd/arm, a subscriber on
drift/car0/cmd/** and a liveliness token, and publishes drift/car0/telemetry/state.
What is checked: the ground-station user commands and reads telemetry; the
observer user reads telemetry but its queries get no reply and its puts are
never delivered; a wrong password, an unknown user and no credentials cannot
open a session; in the fleet, a car cannot command another car.

Last, the json5 snippets of deploy/zenoh/TLS.md are run as written (mutual TLS
plus user/password, certificates made with openssl): the username ACL still
holds over TLS, and a client without a certificate, one dialling an address
outside the car's certificate, or one speaking plain TCP is refused.
Every wait is bounded (deadline <= 5 s).
"""

from __future__ import annotations

import json
import re
import shutil
import socket
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import pytest
import zenoh
from waiting import wait_until

SECURE = Path(__file__).resolve().parents[1] / "deploy" / "zenoh" / "secure"
DEADLINE_S = 5.0
QUERY_TIMEOUT_S = 2.0
PASSWORDS = {"vehicle": "pw-vehicle-7", "ground-station": "pw-gs-3", "observer": "pw-obs-5"}

CMD_ARM = "drift/car0/cmd/arm"
CMD_STOP = "drift/car0/cmd/stop"
TELEMETRY = "drift/car0/telemetry/state"
AGENT_TOKEN = "drift/car0/liveliness/agent"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def load(name: str, **overrides: object) -> zenoh.Config:
    """A shipped config with loopback-only overrides (keys are Zenoh config paths)."""
    config = zenoh.Config.from_file(str(SECURE / name))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    for key, value in overrides.items():
        config.insert_json5(key, json.dumps(value))
    return config


def client_config(name: str, port: int, user: str | None, password: str | None) -> zenoh.Config:
    config = load(name, **{"connect/endpoints": [f"tcp/127.0.0.1:{port}"]})
    if user is None:
        config.insert_json5("transport/auth/usrpwd", "{}")
    else:
        config.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        config.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return config


@dataclass
class Car:
    """The agent's side of the Zenoh link: what it received, and its session."""

    vehicle_id: str
    session: zenoh.Session
    commands: list[tuple[str, bytes]] = field(default_factory=list)
    queries: list[str] = field(default_factory=list)
    peers_alive: list[str] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)
    stop: threading.Event = field(default_factory=threading.Event)
    handles: list[object] = field(default_factory=list)

    def start(self) -> None:
        s = self.session
        vid = self.vehicle_id

        def on_query(query: zenoh.Query) -> None:
            with self.lock:
                self.queries.append(str(query.key_expr))
            query.reply(query.key_expr, b"disarmed")

        def on_command(sample: zenoh.Sample) -> None:
            with self.lock:
                self.commands.append((str(sample.key_expr), sample.payload.to_bytes()))

        def on_alive(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                with self.lock:
                    self.peers_alive.append(str(sample.key_expr))

        self.handles += [
            s.declare_queryable(f"drift/{vid}/cmd/arm", on_query),
            s.declare_subscriber(f"drift/{vid}/cmd/**", on_command),
            s.liveliness().declare_token(f"drift/{vid}/liveliness/agent"),
            s.liveliness().declare_subscriber("drift/*/liveliness/ground-station", on_alive, history=True),
        ]
        publisher = s.declare_publisher(f"drift/{vid}/telemetry/state")
        self.handles.append(publisher)

        def publish() -> None:
            for seq in range(10_000):  # 200 s at 50 Hz: far beyond the module's life
                if self.stop.wait(0.02):
                    return
                publisher.put(json.dumps({"seq": seq, "t_ns": time.monotonic_ns()}).encode())

        threading.Thread(target=publish, name=f"telemetry-{vid}", daemon=True).start()

    def commands_with(self, payload: bytes) -> list[tuple[str, bytes]]:
        with self.lock:
            return [c for c in self.commands if c[1] == payload]


@dataclass
class Network:
    topology: str
    port: int  # where laptops connect: the car (direct) or the router (fleet)
    car0: Car
    car1: Car | None  # fleet only: a second car, to check cars cannot command cars
    sessions: list[zenoh.Session]

    def connect(self, name: str, user: str | None, password: str | None, connect_timeout_ms: int | None = None) -> zenoh.Session:
        config = client_config(name, self.port, user, password)
        if connect_timeout_ms is not None:
            config.insert_json5("connect/timeout_ms", str(connect_timeout_ms))
        session = zenoh.open(config)
        self.sessions.append(session)
        return session


def query(session: zenoh.Session, key: str) -> tuple[list[bytes], float]:
    """Replies to one query (bounded by QUERY_TIMEOUT_S) and how long it took."""
    t0 = time.monotonic()
    replies = [r.ok.payload.to_bytes() for r in session.get(key, timeout=QUERY_TIMEOUT_S) if r.ok is not None]
    return replies, time.monotonic() - t0


@pytest.fixture(scope="module", params=["direct", "fleet"])
def net(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Network]:
    dictionary = tmp_path_factory.mktemp("zenoh-auth") / "usrpwd.txt"
    dictionary.write_text("".join(f"{u}:{p}\n" for u, p in PASSWORDS.items()))
    port = free_port()
    listen = {"listen/endpoints": [f"tcp/127.0.0.1:{port}"], "transport/auth/usrpwd/dictionary_file": str(dictionary)}
    sessions: list[zenoh.Session] = []
    cars: list[Car] = []
    try:
        if request.param == "direct":
            car0 = Car("car0", zenoh.open(load("agent.json5", **listen)))
            sessions.append(car0.session)
            car1 = None
        else:
            router = zenoh.open(load("router.json5", **listen))
            sessions.append(router)
            fleet = []
            for vid in ("car0", "car1"):
                config = client_config("agent-fleet.json5", port, "vehicle", PASSWORDS["vehicle"])
                fleet.append(Car(vid, zenoh.open(config)))
                sessions.append(fleet[-1].session)
            car0, car1 = fleet
        cars = [c for c in (car0, car1) if c is not None]
        for car in cars:
            car.start()
        network = Network(request.param, port, car0, car1, sessions)
        # Ready once a ground station's query reaches every car: all declarations have propagated,
        # so a missing reply later is the ACL's doing, not a race.
        gs = network.connect("ground-station.json5", "ground-station", PASSWORDS["ground-station"])
        for car in cars:
            assert wait_until(lambda: bool(query(gs, f"drift/{car.vehicle_id}/cmd/arm")[0])), request.param
        yield network
    finally:
        for car in cars:
            car.stop.set()
        for session in reversed(sessions):
            session.close()


@pytest.fixture(scope="module")
def gs(net: Network) -> zenoh.Session:
    return net.connect("ground-station.json5", "ground-station", PASSWORDS["ground-station"])


@pytest.fixture(scope="module")
def observer(net: Network) -> zenoh.Session:
    return net.connect("observer.json5", "observer", PASSWORDS["observer"])


def received_telemetry(session: zenoh.Session, key: str = "drift/car0/telemetry/**") -> int:
    got: list[int] = []
    sub = session.declare_subscriber(key, lambda s: got.append(json.loads(s.payload.to_bytes())["seq"]))
    try:
        wait_until(lambda: len(got) >= 5)
        return len(got)
    finally:
        sub.undeclare()


# --- the ground-station user ------------------------------------------------------------------


def test_ground_station_query_on_command_key_gets_the_agents_reply(net: Network, gs: zenoh.Session) -> None:
    before = len(net.car0.queries)
    replies, _ = query(gs, CMD_ARM)
    assert replies == [b"disarmed"]
    assert net.car0.queries[before:] == [CMD_ARM]


def test_ground_station_put_on_command_key_is_delivered(net: Network, gs: zenoh.Session) -> None:
    payload = f"stop-from-gs-{net.topology}".encode()
    gs.put(CMD_STOP, payload)
    assert wait_until(lambda: bool(net.car0.commands_with(payload)))
    assert net.car0.commands_with(payload) == [(CMD_STOP, payload)]


def test_ground_station_receives_telemetry(gs: zenoh.Session) -> None:
    assert received_telemetry(gs) >= 5


def test_liveliness_flows_both_ways_for_the_ground_station(net: Network, gs: zenoh.Session) -> None:
    tokens = [str(r.ok.key_expr) for r in gs.liveliness().get("drift/car0/liveliness/**", timeout=QUERY_TIMEOUT_S) if r.ok]
    assert tokens == [AGENT_TOKEN]
    token = gs.liveliness().declare_token("drift/car0/liveliness/ground-station")
    try:
        assert wait_until(lambda: "drift/car0/liveliness/ground-station" in net.car0.peers_alive)
    finally:
        token.undeclare()


# --- the observer user ------------------------------------------------------------------------


def test_observer_query_on_command_key_gets_no_reply(net: Network, observer: zenoh.Session) -> None:
    before = len(net.car0.queries)
    replies, elapsed = query(observer, CMD_ARM)
    assert replies == []
    # Observed with zenoh 1.10: the query is dropped at the enforcing node and completes at once
    # with no reply, well before its own timeout.
    assert elapsed < QUERY_TIMEOUT_S + 1.0
    assert net.car0.queries[before:] == []


def test_observer_put_on_command_key_is_not_delivered(net: Network, observer: zenoh.Session, gs: zenoh.Session) -> None:
    denied = f"stop-from-observer-{net.topology}".encode()
    marker = f"marker-after-observer-{net.topology}".encode()
    observer.put(CMD_STOP, denied)
    observer.put(CMD_ARM, denied)
    gs.put(CMD_STOP, marker)  # sent after the observer's: once it arrives, the observer's had its chance
    assert wait_until(lambda: bool(net.car0.commands_with(marker)))
    time.sleep(0.3)
    assert net.car0.commands_with(denied) == []


def test_observer_still_receives_telemetry(observer: zenoh.Session) -> None:
    assert received_telemetry(observer) >= 5


def test_observer_sees_the_agents_liveliness(observer: zenoh.Session) -> None:
    tokens = [str(r.ok.key_expr) for r in observer.liveliness().get("drift/car0/liveliness/**", timeout=QUERY_TIMEOUT_S) if r.ok]
    assert tokens == [AGENT_TOKEN]


def test_subscription_wider_than_the_allowed_keys_is_denied_whole(net: Network, observer: zenoh.Session) -> None:
    """drift/** is not inside drift/*/telemetry/**, so its declaration is dropped and a session
    holding only that subscriber gets nothing, not even the telemetry part: the recorder must
    subscribe to drift/*/telemetry/**. (A session that also holds an allowed subscriber does get
    the samples on both, since matching inside a session is local.)"""
    wide_only = net.connect("observer.json5", "observer", PASSWORDS["observer"])
    wide: list[bytes] = []
    narrow: list[bytes] = []
    subs = [
        wide_only.declare_subscriber("drift/**", lambda s: wide.append(s.payload.to_bytes())),
        observer.declare_subscriber("drift/*/telemetry/**", lambda s: narrow.append(s.payload.to_bytes())),
    ]
    try:
        assert wait_until(lambda: len(narrow) >= 10)
        assert wide == []
    finally:
        for sub in subs:
            sub.undeclare()


# --- fleet: a car cannot command another car ---------------------------------------------------


@pytest.mark.parametrize("net", ["fleet"], indirect=True)
def test_vehicle_user_cannot_command_another_car(net: Network, gs: zenoh.Session) -> None:
    assert net.car1 is not None
    car0, car1 = net.car0.session, net.car1
    denied = b"stop-from-car0"
    marker = b"marker-after-car0"
    car0.put("drift/car1/cmd/stop", denied)
    replies, _ = query(car0, "drift/car1/cmd/arm")
    assert replies == []
    gs.put("drift/car1/cmd/stop", marker)
    assert wait_until(lambda: bool(car1.commands_with(marker)))
    time.sleep(0.3)
    assert car1.commands_with(denied) == []
    assert query(gs, "drift/car1/cmd/arm")[0] == [b"disarmed"]


# --- authentication ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("user", "password"),
    [("ground-station", "wrong-password"), ("intruder", "pw-gs-3"), (None, None)],
    ids=["wrong-password", "unknown-user", "no-credentials"],
)
def test_bad_credentials_cannot_open_a_session(net: Network, user: str | None, password: str | None) -> None:
    """A refused handshake looks like an unreachable node: the client keeps retrying until its
    connect.timeout_ms (10 s in the shipped config, 1.5 s here), then zenoh.open raises."""
    t0 = time.monotonic()
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        net.connect("ground-station.json5", user, password, connect_timeout_ms=1500)
    elapsed = time.monotonic() - t0
    assert 1.0 < elapsed < DEADLINE_S


# --- TLS: the snippets of deploy/zenoh/TLS.md, run as written -----------------------------------

TLS_DOC = SECURE.parent / "TLS.md"


def tls_snippets(cert_dir: Path, client_cert: str = "gs") -> tuple[str, str]:
    """The car's and the laptop's json5 fragments from TLS.md, pointed at cert_dir."""
    blocks = re.findall(r"```json5\n(.*?)```", TLS_DOC.read_text(), re.S)
    assert len(blocks) >= 2, "TLS.md lost its json5 snippets"
    car, laptop = (
        b.replace("/etc/drift-hil/tls/", f"{cert_dir}/").replace("/home/me/.config/drift-hil/tls/", f"{cert_dir}/")
        for b in blocks[:2]
    )
    return car, laptop.replace("/gs.", f"/{client_cert}.")


def apply_snippet(config: zenoh.Config, snippet: str) -> zenoh.Config:
    """Insert each top-level key of a json5 fragment into config, as pasting it into the file would."""
    parsed = zenoh.Config.from_json5("{" + snippet + "}")
    keys = re.findall(r"^(\w+):", snippet, re.M)
    assert keys, snippet
    for key in keys:
        config.insert_json5(key, parsed.get_json(key))
    return config


def make_certificates(d: Path) -> None:
    """A CA, the car's certificate (SAN IP:127.0.0.1) and two client certificates, as in TLS.md."""

    def ossl(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True, timeout=30)

    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes"]
    ossl("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "30", "-subj", "/CN=drift-hil test CA")
    for name, cn, ext in [
        ("car0", "car0", "subjectAltName=DNS:car0.local,IP:127.0.0.1\nextendedKeyUsage=serverAuth,clientAuth\n"),
        ("gs", "ground-station", "extendedKeyUsage=clientAuth\n"),
        ("observer", "observer", "extendedKeyUsage=clientAuth\n"),
    ]:
        (d / f"{name}.ext").write_text(ext)
        ossl("req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={cn}")
        ossl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
             "-out", f"{name}.pem", "-days", "30", "-extfile", f"{name}.ext")


@dataclass
class TlsCar:
    car: Car
    port: int
    cert_dir: Path
    sessions: list[zenoh.Session]

    def connect(
        self, user: str, host: str = "127.0.0.1", client_cert: str | None = "gs", scheme: str = "tls", verify_name: bool = True
    ) -> zenoh.Session:
        _, laptop = tls_snippets(self.cert_dir, client_cert or "gs")
        config = apply_snippet(zenoh.Config.from_file(str(SECURE / "ground-station.json5")), laptop)
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("scouting/gossip/enabled", "false")
        config.insert_json5("connect/endpoints", json.dumps([f"{scheme}/{host}:{self.port}"]))
        config.insert_json5("connect/timeout_ms", "1500")
        config.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        config.insert_json5("transport/auth/usrpwd/password", json.dumps(PASSWORDS.get(user, "x")))
        if not verify_name:
            config.insert_json5("transport/link/tls/verify_name_on_connect", "false")
        if client_cert is None:
            config.insert_json5("transport/link/tls/connect_certificate", "null")
            config.insert_json5("transport/link/tls/connect_private_key", "null")
        session = zenoh.open(config)
        self.sessions.append(session)
        return session


@pytest.fixture(scope="module")
def tls_car(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TlsCar]:
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: cannot make the test certificates (apt-get install openssl)")
    cert_dir = tmp_path_factory.mktemp("tls")
    make_certificates(cert_dir)
    dictionary = cert_dir / "usrpwd.txt"
    dictionary.write_text("".join(f"{u}:{p}\n" for u, p in PASSWORDS.items()))
    port = free_port()
    car_snippet, _ = tls_snippets(cert_dir)
    config = apply_snippet(load("agent.json5"), car_snippet)
    # 127.0.0.2 is loopback too, but not in the car certificate's subjectAltName.
    config.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{port}", f"tls/127.0.0.2:{port}"]))
    config.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(dictionary)))
    car = Car("car0", zenoh.open(config))
    net = TlsCar(car, port, cert_dir, [car.session])
    try:
        car.start()
        yield net
    finally:
        car.stop.set()
        for session in reversed(net.sessions):
            session.close()


def test_tls_mtls_ground_station_commands_and_reads_telemetry(tls_car: TlsCar) -> None:
    gs = tls_car.connect("ground-station")
    assert wait_until(lambda: query(gs, CMD_ARM)[0] == [b"disarmed"])
    assert received_telemetry(gs) >= 5


def test_tls_keeps_the_username_acl(tls_car: TlsCar) -> None:
    observer = tls_car.connect("observer", client_cert="observer")
    assert received_telemetry(observer) >= 5  # connected and authorised to read
    assert query(observer, CMD_ARM)[0] == []


@pytest.mark.parametrize(
    ("host", "client_cert", "scheme"),
    [("127.0.0.2", "gs", "tls"), ("127.0.0.1", None, "tls"), ("127.0.0.1", "gs", "tcp")],
    ids=["name-not-in-certificate", "no-client-certificate", "plain-tcp-to-tls-port"],
)
def test_tls_refuses(tls_car: TlsCar, host: str, client_cert: str | None, scheme: str) -> None:
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        tls_car.connect("ground-station", host=host, client_cert=client_cert, scheme=scheme)


def test_tls_name_check_is_what_refuses_an_address_outside_the_certificate(tls_car: TlsCar) -> None:
    """Control for the name-not-in-certificate case: the same address is accepted once the
    client stops checking names (which TLS.md says not to do on a shared network)."""
    gs = tls_car.connect("ground-station", host="127.0.0.2", verify_name=False)
    assert wait_until(lambda: query(gs, CMD_ARM)[0] == [b"disarmed"])

"""deploy/: systemd units, Zenoh configs, install script.

The units are checked twice: key by key against what the car needs (CAN
bring-up parameters, dependency on can0, a restart policy and stop signal that
keep the car safe), and by `systemd-analyze verify` on copies whose
ExecStart= binaries point at stubs (the real ones exist only once installed).
Every Zenoh config must load with zenoh.Config.from_file, and the plain ones
must actually carry telemetry and a command query on loopback.
"""

from __future__ import annotations

import json
import re
import shutil
import socket
import subprocess
import time
from pathlib import Path

import pytest
import zenoh

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
UNITS = DEPLOY / "systemd"
ZENOH = DEPLOY / "zenoh"
INSTALL = DEPLOY / "install-jetson.sh"
ALL_ZENOH_CONFIGS = sorted(ZENOH.rglob("*.json5"))

AGENT_BIN = "/opt/drift-hil/venv/bin/"
GS_BIN = "%h/.local/share/drift-hil/venv/bin/"


# --- a unit-file reader (systemd allows repeated keys, which configparser does not) ------------


def parse_unit(path: Path) -> dict[str, list[tuple[str, str]]]:
    sections: dict[str, list[tuple[str, str]]] = {}
    current: list[tuple[str, str]] | None = None
    for lineno, raw in enumerate(path.read_text().splitlines(), 1):
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], [])
            continue
        assert current is not None, f"{path.name}:{lineno}: key outside a section"
        assert "=" in line and not line.endswith("\\"), f"{path.name}:{lineno}: not a plain key=value line"
        key, value = line.split("=", 1)
        current.append((key.strip(), value.strip()))
    return sections


def values(unit: dict[str, list[tuple[str, str]]], section: str, key: str) -> list[str]:
    return [v for k, v in unit.get(section, []) if k == key]


def one(unit: dict[str, list[tuple[str, str]]], section: str, key: str) -> str:
    found = values(unit, section, key)
    assert len(found) == 1, f"[{section}] {key}: expected exactly one, got {found}"
    return found[0]


def words(unit: dict[str, list[tuple[str, str]]], section: str, key: str) -> list[str]:
    return [w for v in values(unit, section, key) for w in v.split()]


def seconds(span: str) -> float:
    match = re.fullmatch(r"(\d+(?:\.\d+)?)\s*(ms|s|min)?", span)
    assert match, f"unsupported time span {span!r}"
    return float(match.group(1)) * {"ms": 1e-3, "s": 1.0, None: 1.0, "min": 60.0}[match.group(2)]


# --- systemd units ------------------------------------------------------------------------------


def test_can0_unit_brings_the_bus_up_at_1mbit_with_bus_off_recovery_and_a_long_queue() -> None:
    unit = parse_unit(UNITS / "can0.service")
    assert one(unit, "Service", "Type") == "oneshot"
    assert one(unit, "Service", "RemainAfterExit") == "yes"
    starts = values(unit, "Service", "ExecStart")
    assert starts == [
        "/usr/sbin/ip link set can0 type can bitrate 1000000 restart-ms 100",
        "/usr/sbin/ip link set can0 txqueuelen 1000",
        "/usr/sbin/ip link set can0 up",
    ]
    # Bitrate changes need the link down first; a failure there (already down) is ignored ("-").
    assert values(unit, "Service", "ExecStartPre") == ["-/usr/sbin/ip link set can0 down"]
    assert values(unit, "Service", "ExecStop") == ["/usr/sbin/ip link set can0 down"]
    device = "sys-subsystem-net-devices-can0.device"
    assert device in words(unit, "Unit", "BindsTo") and device in words(unit, "Unit", "After")
    assert one(unit, "Install", "WantedBy") == "multi-user.target"


def test_vehicle_agent_unit_depends_on_can0_and_runs_the_agent_on_it() -> None:
    unit = parse_unit(UNITS / "vehicle-agent.service")
    assert "can0.service" in words(unit, "Unit", "Requires")
    assert "can0.service" in words(unit, "Unit", "After")
    exec_start = one(unit, "Service", "ExecStart").split()
    assert exec_start[:5] == [AGENT_BIN + "vehicle-agent", "--can", "can0", "--config", "/etc/drift-hil/agent.json5"]
    assert exec_start[5:] == ["$VEHICLE_AGENT_ARGS"]  # extra arguments from /etc/default/drift-hil
    assert one(unit, "Service", "EnvironmentFile") == "-/etc/default/drift-hil"
    assert one(unit, "Service", "User") == "drift-hil"
    assert one(unit, "Install", "WantedBy") == "multi-user.target"


def test_vehicle_agent_restart_policy_is_bounded_and_documented_as_restarting_disarmed() -> None:
    path = UNITS / "vehicle-agent.service"
    unit = parse_unit(path)
    # Restart after a crash only, never Restart=always (an operator's clean exit stays down).
    assert one(unit, "Service", "Restart") == "on-failure"
    assert seconds(one(unit, "Service", "RestartSec")) >= 1.0
    assert set(words(unit, "Service", "RestartPreventExitStatus")) >= {"2", "78"}
    burst = int(one(unit, "Unit", "StartLimitBurst"))
    interval = seconds(one(unit, "Unit", "StartLimitIntervalSec"))
    assert 1 <= burst <= 10 and interval >= 30.0
    text = path.read_text()
    assert "ALWAYS starts disarmed" in text and "never back in an armed" in text


def test_vehicle_agent_stops_with_a_signal_it_handles_and_a_bounded_grace_period() -> None:
    unit = parse_unit(UNITS / "vehicle-agent.service")
    assert one(unit, "Service", "KillSignal") in {"SIGINT", "SIGTERM"}
    assert one(unit, "Service", "KillMode") == "mixed"  # the signal goes to the agent, not its helpers
    assert 1.0 <= seconds(one(unit, "Service", "TimeoutStopSec")) <= 10.0
    assert one(unit, "Service", "SendSIGKILL") == "yes"
    families = set(words(unit, "Service", "RestrictAddressFamilies"))
    assert {"AF_CAN", "AF_INET", "AF_NETLINK"} <= families


def test_ground_station_user_unit() -> None:
    unit = parse_unit(UNITS / "ground-station.service")
    exec_start = one(unit, "Service", "ExecStart").split()
    assert exec_start == [GS_BIN + "ground-station", "--config", "%E/drift-hil/ground-station.json5", "$GROUND_STATION_ARGS"]
    assert one(unit, "Service", "KillSignal") == "SIGINT"  # lets the MCAP writer finish its file
    assert seconds(one(unit, "Service", "TimeoutStopSec")) >= 5.0
    assert one(unit, "Service", "Restart") == "on-failure"
    assert one(unit, "Install", "WantedBy") == "default.target"  # a user unit: no multi-user.target


def _stubbed_units(tmp_path: Path) -> Path:
    """Copies of the units whose ExecStart binaries are executable stubs under tmp_path."""
    bindir = tmp_path / "bin"
    bindir.mkdir()
    for name in ("vehicle-agent", "ground-station"):
        stub = bindir / name
        stub.write_text("#!/bin/sh\nexit 0\n")
        stub.chmod(0o755)
    for unit in UNITS.glob("*.service"):
        text = unit.read_text().replace(AGENT_BIN, f"{bindir}/").replace(GS_BIN, f"{bindir}/")
        (tmp_path / unit.name).write_text(text)
    return tmp_path


def test_units_pass_systemd_analyze_verify(tmp_path: Path) -> None:
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed; the key-by-key checks above still ran")
    units = _stubbed_units(tmp_path)
    names = [p.name for p in UNITS.glob("*.service")]
    runtime = tmp_path / "runtime"
    runtime.mkdir(mode=0o700)
    env = {"PATH": "/usr/sbin:/usr/bin:/sbin:/bin", "HOME": str(tmp_path), "XDG_RUNTIME_DIR": str(runtime), "SYSTEMD_PAGER": ""}
    runs = {
        "system": [analyze, "verify", "--man=no", "./can0.service", "./vehicle-agent.service"],
        "user": [analyze, "--user", "verify", "--man=no", "./ground-station.service"],
    }
    for scope, cmd in runs.items():
        proc = subprocess.run(cmd, cwd=units, env=env, capture_output=True, text=True, timeout=60)
        output = proc.stdout + proc.stderr
        # verify exits 0 on unknown keys (it only warns), so any line naming one of our units fails too.
        ours = [line for line in output.splitlines() if any(n in line for n in names)]
        assert proc.returncode == 0 and not ours, f"{scope}: rc={proc.returncode}\n{output}"


def test_systemd_analyze_verify_would_catch_a_typo(tmp_path: Path) -> None:
    """The check above can fail: a misspelt key in a copy of the agent unit is reported."""
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed")
    units = _stubbed_units(tmp_path)
    agent = units / "vehicle-agent.service"
    agent.write_text(agent.read_text().replace("KillSignal=", "KilSignal="))
    proc = subprocess.run([analyze, "verify", "--man=no", "./can0.service", "./vehicle-agent.service"],
                          cwd=units, capture_output=True, text=True, timeout=60)
    assert "Unknown key 'KilSignal'" in proc.stdout + proc.stderr


# --- Zenoh configs ------------------------------------------------------------------------------


def test_every_shipped_zenoh_config_is_found() -> None:
    names = {str(p.relative_to(ZENOH)) for p in ALL_ZENOH_CONFIGS}
    assert names == {
        "agent.json5", "ground-station.json5", "router.json5",
        "secure/agent.json5", "secure/agent-fleet.json5", "secure/ground-station.json5",
        "secure/observer.json5", "secure/router.json5",
    }


@pytest.mark.parametrize("path", ALL_ZENOH_CONFIGS, ids=lambda p: str(p.relative_to(ZENOH)))
def test_zenoh_config_loads_and_keeps_scouting_off(path: Path) -> None:
    config = zenoh.Config.from_file(str(path))
    expected_mode = {"router": "router", "ground-station": "client", "observer": "client"}.get(path.stem.split("-fleet")[0], "peer")
    assert json.loads(config.get_json("mode")) == expected_mode
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("scouting/gossip/enabled")) is False


def test_zenoh_config_loader_rejects_a_misspelt_key(tmp_path: Path) -> None:
    """Config.from_file is strict, so the test above would catch a typo in a shipped file."""
    bad = tmp_path / "bad.json5"
    bad.write_text((ZENOH / "agent.json5").read_text().replace("scouting:", "scoutin:"))
    with pytest.raises(zenoh.ZError, match="unknown field `scoutin`"):
        zenoh.Config.from_file(str(bad))


@pytest.mark.parametrize("name", ["agent.json5", "router.json5"])
def test_secure_listeners_authenticate_and_deny_by_default(name: str) -> None:
    config = zenoh.Config.from_file(str(ZENOH / "secure" / name))
    acl = json.loads(config.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert json.loads(config.get_json("transport/auth/usrpwd/dictionary_file")) == "/etc/drift-hil/usrpwd.txt"
    rules = {r["id"]: r for r in acl["rules"]}
    users = {u: s["id"] for s in acl["subjects"] for u in s["usernames"]}
    may_send_commands = {
        user
        for user, subject in users.items()
        for policy in acl["policies"] if subject in policy["subjects"]
        for rule in map(rules.__getitem__, policy["rules"])
        if "ingress" in rule["flows"] and {"put", "query"} & set(rule["messages"])
        and any(k.startswith("drift/*/cmd") for k in rule["key_exprs"])
    }
    assert may_send_commands == {"ground-station"}


def test_example_dictionary_names_exactly_the_acl_users() -> None:
    lines = (ZENOH / "secure" / "usrpwd.example.txt").read_text().split()
    example_users = {line.split(":", 1)[0] for line in lines}
    router = json.loads(zenoh.Config.from_file(str(ZENOH / "secure" / "router.json5")).get_json("access_control"))
    assert example_users == {u for s in router["subjects"] for u in s["usernames"]}
    clients = {p.stem: json.loads(zenoh.Config.from_file(str(p)).get_json("transport/auth/usrpwd/user"))
               for p in (ZENOH / "secure").glob("*.json5") if p.stem not in ("agent", "router")}
    assert clients == {"agent-fleet": "vehicle", "ground-station": "ground-station", "observer": "observer"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _loopback(path: Path, **overrides: object) -> zenoh.Config:
    config = zenoh.Config.from_file(str(path))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    for key, value in overrides.items():
        config.insert_json5(key, json.dumps(value))
    return config


@pytest.mark.parametrize("topology", ["direct", "router"])
def test_plain_configs_carry_telemetry_and_commands_on_loopback(topology: str) -> None:
    port = _free_port()
    endpoint = [f"tcp/127.0.0.1:{port}"]
    sessions: list[zenoh.Session] = []
    try:
        if topology == "direct":
            car = zenoh.open(_loopback(ZENOH / "agent.json5", **{"listen/endpoints": endpoint}))
            sessions.append(car)
        else:
            sessions.append(zenoh.open(_loopback(ZENOH / "router.json5", **{"listen/endpoints": endpoint})))
            # The car as documented for a fleet: agent.json5 with the router in connect.endpoints.
            car = zenoh.open(_loopback(ZENOH / "agent.json5", **{"listen/endpoints": [], "connect/endpoints": endpoint}))
            sessions.append(car)
        car.declare_queryable("drift/car0/cmd/arm", lambda q: q.reply(q.key_expr, b"disarmed"))
        gs = zenoh.open(_loopback(ZENOH / "ground-station.json5", **{"connect/endpoints": endpoint}))
        sessions.append(gs)
        got: list[bytes] = []
        gs.declare_subscriber("drift/car0/telemetry/**", lambda s: got.append(s.payload.to_bytes()))
        replies: list[bytes] = []
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and not (got and replies):
            car.put("drift/car0/telemetry/state", b"{}")
            if not replies:
                replies = [r.ok.payload.to_bytes() for r in gs.get("drift/car0/cmd/arm", timeout=1.0) if r.ok]
            time.sleep(0.05)
        assert got and got[0] == b"{}"
        assert replies == [b"disarmed"]
    finally:
        for s in reversed(sessions):
            s.close()


# --- install script -----------------------------------------------------------------------------


def test_install_script_parses() -> None:
    proc = subprocess.run(["bash", "-n", str(INSTALL)], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr


def test_install_script_is_shellcheck_clean() -> None:
    shellcheck = shutil.which("shellcheck")
    if shellcheck is None:
        pytest.skip("shellcheck is not installed (apt-get install shellcheck); bash -n still ran")
    proc = subprocess.run([shellcheck, str(INSTALL)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def _dry_run(*args: str) -> list[str]:
    proc = subprocess.run(["bash", str(INSTALL), "--dry-run", *args], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc.stdout.splitlines()


def test_install_script_plan_installs_what_the_units_expect() -> None:
    plan = _dry_run()
    commands = [line[2:] for line in plan if line.startswith("+ ")]
    joined = "\n".join(commands)
    assert "apt-get install -y --no-install-recommends can-utils iproute2 python3-venv" in joined
    assert "python3 -m venv /opt/drift-hil/venv" in commands or "/opt/drift-hil/venv/bin/python" in joined
    assert f"/opt/drift-hil/venv/bin/pip install --upgrade {REPO}" in commands
    # The unit's ExecStart binary is the one the venv provides.
    assert AGENT_BIN + "vehicle-agent" == one(parse_unit(UNITS / "vehicle-agent.service"), "Service", "ExecStart").split()[0]
    installs = {c.split()[-1]: c.split()[-2] for c in commands if c.startswith("install -m")}
    assert installs["/etc/systemd/system/can0.service"] == str(UNITS / "can0.service")
    assert installs["/etc/systemd/system/vehicle-agent.service"] == str(UNITS / "vehicle-agent.service")
    assert installs["/etc/default/drift-hil"] == str(DEPLOY / "env" / "drift-hil")
    agent_dest = next(d for d in installs if d.startswith("/etc/drift-hil/agent.json5"))
    assert installs[agent_dest] == str(ZENOH / "agent.json5")
    assert "systemctl enable can0.service vehicle-agent.service" in commands
    assert commands.index("systemctl daemon-reload") < commands.index("systemctl enable can0.service vehicle-agent.service")
    assert not any(c.startswith("systemctl restart") for c in commands)  # only with --now


def test_install_script_secure_plan_uses_the_acl_config_and_a_generated_dictionary() -> None:
    plan = _dry_run("--secure", "--now")
    commands = [line[2:] for line in plan if line.startswith("+ ")]
    installs = {c.split()[-1]: c.split()[-2] for c in commands if c.startswith("install -m")}
    agent_dest = next(d for d in installs if d.startswith("/etc/drift-hil/agent.json5"))
    assert installs[agent_dest] == str(ZENOH / "secure" / "agent.json5")
    assert any(c.startswith("write /etc/drift-hil/usrpwd.txt") for c in commands) or "keeping existing /etc/drift-hil/usrpwd.txt" in plan
    assert "systemctl restart can0.service vehicle-agent.service" in commands


def test_install_script_rejects_unknown_arguments() -> None:
    proc = subprocess.run(["bash", str(INSTALL), "--dry-run", "--bogus"], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 1 and "unknown argument: --bogus" in proc.stderr


# --- docs ---------------------------------------------------------------------------------------


def test_readme_documents_every_deploy_file() -> None:
    readme = (DEPLOY / "README.md").read_text()
    files = [p.relative_to(DEPLOY) for p in DEPLOY.rglob("*") if p.is_file() and p.name != "README.md"]
    missing = [str(f) for f in files if str(f) not in readme]
    assert not missing, f"deploy/README.md does not mention {missing}"

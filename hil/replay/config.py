"""What a replay builds the agent and the virtual car with: its options, else the log's metadata.

Also the controller-override plumbing (a deep merge into the parameter
file, written back as TOML to a temporary file the agent loads).
"""
from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from typing import Optional

import tomli_w

from .log import ReplayError, ReplayLog


@dataclass
class ReplayOptions:
    """What the agent is built with; None means: from the log's metadata (else the lockstep default).

    controller_file / controller_overrides are the hook for replaying a
    changed controller: overrides are deep-merged into the parameter file,
    e.g. {"circle": {"gains": {"kp_r": 0.7}}} or {"controller": {"slew": 2.0}}."""

    controller_file: Optional[str] = None
    controller_overrides: Optional[dict] = None
    estimator: Optional[str] = None
    control_hz: Optional[int] = None
    plan_overrides: Optional[dict] = None
    safety_file: Optional[str] = None
    controller: Optional[str] = None  # "robust" | "paper"


def _meta_int(meta: dict, key: str, default: int) -> int:
    try:
        return int(float(meta[key]))
    except (KeyError, ValueError):
        return default


def _meta_json(meta: dict, key: str):
    """A metadata value the run wrote as JSON (plan_overrides); None when absent."""
    s = meta.get(key)
    if s is None:
        return None
    try:
        return json.loads(s)
    except ValueError:
        raise ReplayError(f"metadata {key!r}: not JSON: {s!r}") from None


def _deep_merge(base: dict, over: dict, where: str = "") -> dict:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict):
            b = out.get(k, {})
            if not isinstance(b, dict):
                raise ReplayError(f"controller override {where}{k}: not a table in the parameter file")
            out[k] = _deep_merge(b, v, f"{where}{k}.")
        else:
            out[k] = v
    return out


def dump_toml(d: dict) -> str:
    """A parameter-file dict as TOML (tomli_w; the temp controller file of a replay with overrides)."""
    try:
        return tomli_w.dumps(d)
    except TypeError as e:
        raise ReplayError(f"controller override: not TOML: {e}") from None


def _controller_file(opts: ReplayOptions) -> tuple[Optional[str], Optional[str]]:
    """(path for AgentConfig.controller_file, temp file to delete afterwards)."""
    if not opts.controller_overrides:
        return opts.controller_file, None
    from vehicle_agent import manoeuvres

    try:
        base = manoeuvres.load_params_file(opts.controller_file)
    except manoeuvres.ParamsError as e:
        raise ReplayError(str(e)) from None
    merged = _deep_merge(base, opts.controller_overrides)
    fd, tmp = tempfile.mkstemp(prefix="replay-controller-", suffix=".toml")
    with os.fdopen(fd, "w") as f:
        f.write(dump_toml(merged))
    return tmp, tmp


def agent_config(log: ReplayLog, opts: ReplayOptions) -> tuple[dict, list[str]]:
    """The agent's settings: options, else the log's metadata, else the lockstep defaults (noted)."""
    meta, notes = log.meta, []

    def pick(key, opt, default, conv):
        if opt is not None:
            return opt
        if key in meta:
            return conv(meta[key])
        if log.kind == "mcap":
            notes.append(f"metadata has no {key!r}: assumed {default!r}")
        return default

    cfg = {
        "control_hz": pick("control_hz", opts.control_hz, 200, lambda s: int(float(s))),
        "estimator": pick("estimator", opts.estimator, "ukf", str),
        # logs older than issue 12 have no "controller" key: they were flown with the paper's law; a CAN
        # capture has no metadata at all and comes from the agent's default
        "controller": pick("controller", opts.controller, "paper" if log.kind == "mcap" else "robust", str),
        "plan_overrides": opts.plan_overrides if opts.plan_overrides is not None else (
            _meta_json(meta, "plan_overrides") or {}),
    }
    if opts.plan_overrides is None and "plan_overrides" not in meta and log.kind == "mcap":
        notes.append("metadata has no 'plan_overrides': assumed none")
    if not isinstance(cfg["plan_overrides"], dict):
        raise ReplayError(f"plan_overrides must be a table, got {cfg['plan_overrides']!r}")
    if opts.controller_file:
        cfg["controller_file"] = opts.controller_file
    if opts.controller_overrides:
        cfg["controller_overrides"] = json.dumps(opts.controller_overrides, separators=(",", ":"))
    return cfg, notes


def _profile(log: ReplayLog):
    """The agent's vehicle profile named in the metadata (LockstepRun writes RunConfig.params.name)."""
    from vehicle_agent.params import SIM, profile

    name = log.meta.get("profile")
    if name is None:
        return SIM
    if "profile_params" in log.meta:  # a profile file's car: rebuilt from its fields, the file may be gone
        from vehicle_agent.params import PROFILES, with_overrides

        try:
            fields = json.loads(log.meta["profile_params"])
            base = PROFILES.get(name, SIM)
            return with_overrides(base.with_(name=name), fields)
        except ValueError as e:
            raise ReplayError(f"metadata profile_params: {e}") from None
    try:
        return profile(name)
    except ValueError as e:
        raise ReplayError(f"metadata profile: {e}") from None


def _parse_faults(meta: dict) -> list:
    """Faults from metadata 'faults': 'link-loss@6 motor-error:RL@7' (LockstepRun writes str(Fault)s)."""
    from hil.faults import parse_fault

    s = meta.get("faults") or ""
    try:
        return [parse_fault(x) for x in s.replace(",", " ").split()]
    except ValueError as e:
        raise ReplayError(f"metadata 'faults' {s!r}: {e}") from None


def plant_config(log: ReplayLog, seed: Optional[int] = None):
    from ..imu_emu import ImuEmuConfig
    from ..virtual_car import CarConfig

    from vehicle_agent.params import with_overrides

    meta = log.meta
    kw = {}
    if "plant" in meta:  # the --plant overrides (JSON), which include the old plant_mu / plant_C_alpha
        try:
            kw = json.loads(meta["plant"])
        except ValueError as e:
            raise ReplayError(f"metadata plant: {e}") from None
    else:
        for key, attr in (("plant_mu", "mu"), ("plant_C_alpha", "C_alpha")):
            if key in meta:
                kw[attr] = float(meta[key])
    base = _profile(log)
    try:
        params = with_overrides(base, kw)
    except ValueError as e:
        raise ReplayError(f"metadata plant: {e}") from None
    try:
        imu = ImuEmuConfig.mode(meta.get("imu", "default"), float(meta.get("imu_latency_s", 0.0)))
    except ValueError as e:
        raise ReplayError(f"metadata imu: {e}") from None
    return CarConfig(params=params, plant_hz=_meta_int(meta, "plant_hz", 1000),
                     seed=seed if seed is not None else _meta_int(meta, "seed", 0), imu=imu)

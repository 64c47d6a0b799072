"""The paper's two manoeuvres as controller plans, built from controller_params.toml.

The equilibrium torques are solved when a plan is built (offline with respect
to the control loop: the agent builds plans at start-up, never inside a
control period), and the mirrored hold of a figure-eight reuses the mirror of
the first solution, as the paper suggests.
"""
from __future__ import annotations

import math
import sys
from dataclasses import fields, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from protocol import keys

from . import equilibrium, sysid
from .config_check import ParamsError, check_controller_config
from .controller import ControllerParams, Gains, Plan, Pulse, Segment
from .stop_phase import StopParams
from .params import SIM, VehicleParams

DEFAULT_PARAMS_FILE = Path(__file__).with_name("controller_params.toml")
MANOEUVRES = keys.MANOEUVRE_VERBS


class NoSysidTable(ParamsError):
    """The controller parameter file has no [sysid] table (an older file): the car simply cannot fly sysid."""


def load_params_file(path: str | Path | None = None) -> dict[str, Any]:
    p = Path(path) if path else DEFAULT_PARAMS_FILE
    try:
        with open(p, "rb") as f:
            doc = tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise ParamsError(f"cannot read controller parameters {p}: {e}") from None
    return dict(check_controller_config(doc, str(p)))  # a bad value stops start-up, not a drift


def _build(cls, d: dict, where: str):
    known = {f.name for f in fields(cls)}
    extra = set(d) - known
    if extra:
        raise ParamsError(f"unknown keys in [{where}]: {', '.join(sorted(extra))}")
    try:
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()})
    except TypeError as e:
        raise ParamsError(f"[{where}]: {e}") from None


def controller_params(cfg: dict | None = None, p: VehicleParams = SIM) -> ControllerParams:
    cfg = cfg or load_params_file()
    c = dict(cfg.get("controller", {}))
    cp = _build(ControllerParams, c, "controller")
    return replace(cp, tau_max=min(cp.tau_max, p.tau_max), stop=stop_params(cfg, p, min(cp.tau_max, p.tau_max)))


def stop_params(cfg: dict, p: VehicleParams = SIM, tau_max: float = math.inf) -> StopParams:
    """[stop] of the parameter file, with m * R_w from the profile; checked against its friction circle."""
    d = dict(cfg.get("stop", {}))
    if "mass_rw" in d:
        raise ParamsError("[stop] mass_rw comes from the vehicle profile (m * Rw), not from the file")
    sp = _build(StopParams, {**d, "mass_rw": p.m * p.Rw}, "stop")
    try:
        sp.check(mu_g=p.mu * p.g, tau_max=tau_max)
    except ValueError as e:
        raise ParamsError(str(e)) from None
    return sp


@lru_cache(maxsize=64)
def _tau_star(u: float, beta: float, r: float, p: VehicleParams):
    """tau* from the car's equilibrium map (a profile file's, else the shipped one) when it covers the point,
    else solved (at start-up only)."""
    from . import eqmap

    try:
        m = eqmap.map_for(p)
        if abs(abs(r) - m.r) < 1e-9:
            return tuple(float(x) for x in m.tau(u, beta, 1 if r > 0 else -1))
    except (eqmap.MapError, OSError, ValueError):
        pass
    return equilibrium.solve(u, beta, r, p).tau


def plan(name: str, cfg: dict | None = None, p: VehicleParams = SIM, **over) -> Plan:
    """Build a manoeuvre plan; `over` overrides keys of its [name] table (e.g. hold_s)."""
    if name not in MANOEUVRES:
        raise ValueError(f"unknown manoeuvre {name!r}; known: {', '.join(MANOEUVRES)}")
    cfg = cfg or load_params_file()
    if name == "sysid":
        return _sysid_plan(cfg, p, over)
    try:
        m = {**cfg[name], **over}
        gains = _build(Gains, dict(m.get("gains", {})), f"{name}.gains")
        pulse = _build(Pulse, dict(m.get("pulse", {})), f"{name}.pulse")
        u, beta, r = float(m["u"]), math.radians(float(m["beta_deg"])), float(m["r"])
        w_u, w_r = tuple(m["w_u"]), tuple(m["w_r"])
        accel_s, pulse_s, hold_s, stop_s = (float(m[k]) for k in ("accel_s", "pulse_s", "hold_s", "stop_s"))
    except KeyError as e:
        raise ParamsError(f"[{name}] is missing {e}") from None
    notes: tuple[str, ...] = ()
    try:
        tau = _tau_star(u, beta, r, p)
    except equilibrium.InfeasibleEquilibrium:
        # the profile's car cannot hold the commanded drift: fly the nearest one (vehicle_agent/feasible.py)
        from .feasible import nearest_drift

        e = nearest_drift(u, beta, r, p)
        notes = (f"{name}: the commanded drift (u {u:.2f} m/s, beta {math.degrees(beta):.1f} deg, r {r:.2f} rad/s) "
                 f"is not feasible on profile {p.name!r}; flying the nearest feasible drift, r {e.r:.3f} rad/s "
                 f"(same u and beta)",)
        tau, r = e.tau, e.r
    hold = dict(w_u=w_u, w_r=w_r, gains=gains)
    segs = [
        Segment("accelerate", accel_s, u=u),
        Segment("pulse", pulse_s, u=u, beta=beta, r=r, pulse=pulse),
        Segment("hold", hold_s, u=u, beta=beta, r=r, tau_star=tau, **hold),
    ]
    if name == "figure-eight":
        segs += [
            Segment("pulse", pulse_s, u=u, beta=-beta, r=-r, pulse=pulse),
            Segment("hold", hold_s, u=u, beta=-beta, r=-r, tau_star=equilibrium.mirror_tau(tau), **hold),
        ]
    segs.append(Segment("stop", stop_s))
    return Plan(name, tuple(segs), notes)


def _sysid_plan(cfg: dict, p: VehicleParams, over: dict) -> Plan:
    """The identification manoeuvre (vehicle_agent/sysid.py) from the [sysid] table."""
    if "sysid" not in cfg:
        raise NoSysidTable("the controller parameter file has no [sysid] table")
    cp = controller_params(cfg, p)
    try:
        return Plan("sysid", tuple(sysid.build(cfg["sysid"], p, cp.slew, Segment, over)))
    except sysid.SysidError as e:
        raise ParamsError(str(e)) from None

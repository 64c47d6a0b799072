"""Value checks of a controller parameter file (controller_params.toml), run when it is loaded.

Why: manoeuvres builds the controller's dataclasses straight from the TOML
tables, so a typo that is still valid TOML (hold_s = -8, kp_r = "0.3",
slew = nan, w_r with three entries) was accepted at start-up and surfaced
halfway through a drift, as a TypeError in the control loop or as a plan
that never ends. Checked here, the agent refuses the file before it opens
the CAN bus (vehicle-agent exit 78) and hil replay refuses it with exit 2.

The rules are deliberately loose (finite, sign, shape), not a second copy of
the tuning: any number anywhere in the file must be finite; the keys below
have a sign and shape; keys not listed (a new controller's tables) are left
to the dataclass builders, which refuse unknown names.
"""
from __future__ import annotations

import math
from typing import Any, Callable, Mapping


class ParamsError(ValueError):
    """The controller parameter file is missing a key or has a bad value (vehicle_agent.manoeuvres re-exports it)."""

Check = Callable[[Any], str]  # "" when fine, else what is allowed


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _finite(v: Any) -> str:
    return "" if _number(v) and math.isfinite(v) else "a finite number"


def _positive(v: Any) -> str:
    return "" if _number(v) and math.isfinite(v) and v > 0 else "a finite number > 0"


def _nonneg(v: Any) -> str:
    return "" if _number(v) and math.isfinite(v) and v >= 0 else "a finite number >= 0"


def _nonzero(v: Any) -> str:
    return "" if _number(v) and math.isfinite(v) and v != 0 else "a finite number other than 0"


def _angle_deg(v: Any) -> str:
    return "" if _number(v) and math.isfinite(v) and -90 < v < 90 else "a number of degrees in (-90, 90)"


def _vec4(v: Any) -> str:
    ok = isinstance(v, (list, tuple)) and len(v) == 4 and all(_number(x) and math.isfinite(x) for x in v)
    return "" if ok else "a list of 4 finite numbers (FL, FR, RL, RR)"


GAINS: dict[str, Check] = {
    **{k: _nonneg for k in ("kp_u", "ki_u", "kd_u", "kp_r", "ki_r", "kd_r", "kp_beta")},
    **{k: _positive for k in ("tau_u_bar", "tau_r_bar", "zi_u_bar", "zi_r_bar")},
}
PULSE: dict[str, Check] = {"diff": _finite, "common": _finite, "switch_r": _positive}
CONTROLLER: dict[str, Check] = {"tau_max": _positive, "slew": _positive, "acc_kp": _nonneg, "acc_ki": _nonneg,
                                "acc_tau_max": _positive}
MANOEUVRE: dict[str, Check] = {"u": _positive, "beta_deg": _angle_deg, "r": _nonzero, "accel_s": _positive,
                               "pulse_s": _positive, "hold_s": _positive, "stop_s": _nonneg, "w_u": _vec4,
                               "w_r": _vec4}
SUBTABLES = {"gains": GAINS, "pulse": PULSE}
MANOEUVRE_TABLES = ("circle", "figure-eight")


def problems(doc: Mapping[str, Any]) -> list[str]:
    """Every bad value of a parsed controller file, as 'table.key = value: expected ...' (empty: fine)."""
    out: list[str] = []

    def walk(table: Mapping[str, Any], where: str, rules: Mapping[str, Any]) -> None:
        for k, v in table.items():
            rule = rules.get(k)
            if isinstance(v, Mapping):
                walk(v, f"{where}.{k}" if where else k, rule if isinstance(rule, Mapping) else SUBTABLES.get(k, {}))
                continue
            if callable(rule):
                why = rule(v)
            elif rules is MANOEUVRE:  # plan() reads named keys only: an unknown one (a typo) would be ignored
                out.append(f"[{where}] unknown key {k!r}; known: {', '.join([*MANOEUVRE, *SUBTABLES])}")
                continue
            elif _number(v):
                why = _finite(v)  # a key this module does not know: still no nan / inf
            elif isinstance(v, (list, tuple)):
                why = "" if all(not _number(x) or math.isfinite(x) for x in v) else "finite numbers"
            else:
                why = ""
            if why:
                out.append(f"[{where}] {k} = {v!r}: expected {why}" if where else f"{k} = {v!r}: expected {why}")

    rules: dict[str, Any] = {"controller": CONTROLLER, **{t: MANOEUVRE for t in MANOEUVRE_TABLES}}
    walk(doc, "", rules)
    return out


def check_controller_config(doc: Mapping[str, Any], source: str) -> Mapping[str, Any]:
    """doc if every value is usable, else ParamsError naming the file and the first bad value."""
    bad = problems(doc)
    if bad:
        more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
        raise ParamsError(f"{source}: {bad[0]}{more}")
    return doc

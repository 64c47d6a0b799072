"""Vehicle parameter profiles.

The paper's simulation set is the nominal profile (DESIGN.md fixes this);
the hardware table differs only in tau_max, and is kept as a separate named
profile so a log always says which car it was made for.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from functools import cached_property

G = 9.81


@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters of the double-track model (SI units)."""

    m: float = 7.0
    Iz: float = 0.18
    lf: float = 0.175
    lr: float = 0.175
    b: float = 0.310
    Rw: float = 0.048
    C_alpha: float = 46.0
    mu: float = 0.85
    eta: float = 0.995
    v_eps: float = 0.08
    T_m: float = 0.035
    taudot_max: float = 5.0
    tau_max: float = 0.8
    g: float = G
    # Drive-train mapping used on the CAN bus only: motor torque on the bus
    # = wheel torque / gear_ratio * wheel_dir[i].
    gear_ratio: float = 1.0
    wheel_dir: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    name: str = "sim"

    @cached_property
    def Fz(self) -> float:
        """Static normal load per wheel (the paper neglects load transfer)."""
        return self.m * self.g / 4.0

    @cached_property
    def wheel_xy(self) -> tuple[tuple[float, float], ...]:
        """Wheel centres FL, FR, RL, RR in the body frame."""
        hb = self.b / 2.0
        return ((self.lf, hb), (self.lf, -hb), (-self.lr, hb), (-self.lr, -hb))

    def with_(self, **kw) -> "VehicleParams":
        return replace(self, **kw)


SIM = VehicleParams()
HARDWARE = VehicleParams(tau_max=1.2, name="hardware")

PROFILES: dict[str, VehicleParams] = {"sim": SIM, "hardware": HARDWARE}


def profile(name: str) -> VehicleParams:
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown vehicle profile {name!r}; known: {', '.join(PROFILES)}") from None


# --------------------------------------------------------------------------- field table
@dataclass(frozen=True)
class FieldSpec:
    """What a physical field of VehicleParams may be set to from outside (CLI, profile files, sweeps).

    The bounds are physical plausibility for a 1:10 to full-size car, not the
    range the controller works in: they catch typos (a negative mass, mu=85
    instead of 0.85) before anything is built. Values must be finite and lie in
    [lo, hi]; fields with lo == 0 must be strictly positive.
    """

    unit: str
    lo: float
    hi: float
    doc: str

    def check(self, name: str, value: float) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParamError(f"{name}={value!r}: not a number")
        v = float(value)
        if not math.isfinite(v):
            raise ParamError(f"{name}={value!r}: must be finite, in [{self.lo:g}, {self.hi:g}]{self._u}")
        if v < self.lo or v > self.hi or (self.lo == 0.0 and v <= 0.0):
            lo = "(0" if self.lo == 0.0 else f"[{self.lo:g}"
            raise ParamError(f"{name}={value!r}: out of range {lo}, {self.hi:g}]{self._u} ({self.doc})")
        return v

    @property
    def _u(self) -> str:
        return f" {self.unit}" if self.unit else ""


class ParamError(ValueError):
    """A physical parameter given from outside is unknown, not a number or out of range."""


# The one table of settable physical fields (DESIGN.md "Cars that differ from the model"):
# --plant / --param / profile files / hil sweep ranges all read it.
FIELDS: dict[str, FieldSpec] = {
    "m": FieldSpec("kg", 0.0, 5000.0, "mass"),
    "Iz": FieldSpec("kg m^2", 0.0, 10000.0, "yaw inertia"),
    "lf": FieldSpec("m", 0.0, 5.0, "CG to front axle"),
    "lr": FieldSpec("m", 0.0, 5.0, "CG to rear axle"),
    "b": FieldSpec("m", 0.0, 5.0, "track width"),
    "Rw": FieldSpec("m", 0.0, 1.0, "wheel radius"),
    "C_alpha": FieldSpec("N/rad", 0.0, 1e6, "cornering stiffness per tyre"),
    "mu": FieldSpec("", 0.0, 3.0, "friction coefficient"),
    "eta": FieldSpec("", 0.0, 1.0, "friction-circle share of the longitudinal force"),
    "v_eps": FieldSpec("m/s", 0.0, 10.0, "slip regularisation speed"),
    "T_m": FieldSpec("s", 0.0, 10.0, "motor torque time constant"),
    "taudot_max": FieldSpec("N m/s", 0.0, 1e5, "motor torque slew limit"),
    "tau_max": FieldSpec("N m", 0.0, 1e4, "wheel torque limit"),
}
assert set(FIELDS) <= {f.name for f in fields(VehicleParams)}


def field_names() -> str:
    return ", ".join(FIELDS)


def check_field(name: str, value) -> float:
    """The value of one physical field, checked; ParamError names the valid fields for an unknown one."""
    spec = FIELDS.get(name)
    if spec is None:
        raise ParamError(f"unknown vehicle parameter {name!r}; valid: {field_names()}")
    return spec.check(name, value)


def parse_assignment(text: str) -> tuple[str, float]:
    """'mu=0.8' -> ('mu', 0.8), checked against FIELDS."""
    name, sep, val = text.partition("=")
    name = name.strip()
    if not sep:
        raise ParamError(f"{text!r}: expected NAME=VALUE with NAME one of {field_names()}")
    if name not in FIELDS:
        raise ParamError(f"unknown vehicle parameter {name!r}; valid: {field_names()}")
    try:
        v = float(val)
    except ValueError:
        raise ParamError(f"{name}={val!r}: not a number") from None
    return name, check_field(name, v)


def parse_assignments(texts) -> dict[str, float]:
    """Several NAME=VALUE texts; a later one of the same name wins (like repeated flags)."""
    out: dict[str, float] = {}
    for t in texts or ():
        k, v = parse_assignment(t)
        out[k] = v
    return out


def with_overrides(base: VehicleParams, over: dict) -> VehicleParams:
    """`base` with checked physical overrides; the name is kept (the overrides travel separately)."""
    if not over:
        return base
    return replace(base, **{k: check_field(k, v) for k, v in over.items()})


def physical_dict(p: VehicleParams) -> dict[str, float]:
    return {k: float(getattr(p, k)) for k in FIELDS}

"""Vehicle parameter profiles.

The paper's simulation set is the nominal profile (DESIGN.md fixes this);
the hardware table differs only in tau_max, and is kept as a separate named
profile so a log always says which car it was made for.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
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

"""What a campaign is: the swept ranges, the design over them, and the runs it makes.

Pure (no Ray, no I/O): the same `SweepSpec` always gives the same list of
`RunSpec`s, and each run is named by a hash of everything that decides its
outcome, so a table row can be matched to its run across restarts and machines.

The design is a scrambled Sobol sequence (or a Latin hypercube) from
scipy.stats.qmc, seeded by `design_seed`. Sobol is the default because it is
prefix-stable: `--samples 400` starts with the same 200 points as
`--samples 200`, so growing a campaign on the same DIR resumes it instead of
starting over. Each design point is run with K noise seeds 0..K-1.
"""
from __future__ import annotations

import hashlib
import json
import math
import warnings
from dataclasses import dataclass, field
from typing import Optional

from vehicle_agent.params import FIELDS, ParamError, check_field, field_names, parse_assignment

SCENARIOS = ("circle", "figure-eight")
RUNNERS = ("run", "sim")  # hil run (lockstep over CAN) or hil sim (no CAN)
DESIGNS = ("sobol", "lhs")
KEEPS = ("fail", "all", "none")
SIG_DIGITS = 6  # design values are rounded to this many significant digits: readable rows, exact keys


class SpecError(ValueError):
    """A campaign that cannot be run as given (one line, for exit 2)."""


@dataclass(frozen=True)
class ParamRange:
    """One swept physical field, `name=lo:hi`, both ends checked like `--plant name=value`."""

    name: str
    lo: float
    hi: float

    def at(self, x: float) -> float:
        """The value at unit coordinate x in [0, 1), rounded to SIG_DIGITS and checked again."""
        v = self.lo + (self.hi - self.lo) * float(x)
        return check_field(self.name, float(f"{v:.{SIG_DIGITS}g}"))


def parse_range(text: str) -> ParamRange:
    """'mu=0.7:1.0' -> ParamRange('mu', 0.7, 1.0); ParamError (one line) for anything else.

    Each end goes through parse_assignment, so names and values are checked exactly as `--plant` checks them.
    """
    name, sep, rng = text.partition("=")
    if not sep:
        raise ParamError(f"{text!r}: expected NAME=LO:HI with NAME one of {field_names()}")
    lo_s, colon, hi_s = rng.partition(":")
    name, lo = parse_assignment(f"{name}={lo_s}")
    if not colon:
        raise ParamError(f"{text!r}: expected a range NAME=LO:HI, e.g. {name}=0.7:1.0 (a fixed value is "
                         f"--plant in hil run)")
    _, hi = parse_assignment(f"{name}={hi_s}")
    if not lo < hi:
        raise ParamError(f"{name}={rng!r}: LO must be below HI")
    return ParamRange(name, lo, hi)


@dataclass(frozen=True)
class RunSpec:
    """Everything that decides one run's outcome; `key` hashes all of it.

    `controller` is None when the command did not choose one (the agent's
    default), so adding the option later does not rename existing runs.
    """

    scenario: str
    runner: str
    seed: int
    plant: tuple[tuple[str, float], ...]  # (field, value) in FIELDS order
    sample: int = field(default=0, compare=False)  # design index: for people, not part of the key
    hold_s: Optional[float] = None
    imu: str = "default"
    faults: tuple[str, ...] = ()
    controller: Optional[str] = None
    profile: str = "sim"

    def identity(self) -> dict:
        d = {"scenario": self.scenario, "runner": self.runner, "seed": self.seed, "plant": dict(self.plant),
             "hold_s": self.hold_s, "imu": self.imu, "faults": list(self.faults), "profile": self.profile}
        if self.controller is not None:
            d["controller"] = self.controller
        return d

    @property
    def key(self) -> str:
        blob = json.dumps(self.identity(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def to_dict(self) -> dict:
        """Plain data for a Ray task (no project classes cross the wire)."""
        return {**self.identity(), "plant": [list(p) for p in self.plant], "sample": self.sample, "key": self.key}


@dataclass(frozen=True)
class SweepSpec:
    scenario: str
    params: tuple[ParamRange, ...]
    samples: int
    seeds: int = 1
    runner: str = "run"
    design: str = "sobol"
    design_seed: int = 0
    hold_s: Optional[float] = None
    imu: str = "default"
    faults: tuple[str, ...] = ()
    controller: Optional[str] = None

    def __post_init__(self):
        if self.scenario not in SCENARIOS:
            raise SpecError(f"unknown scenario {self.scenario!r}; known: {', '.join(SCENARIOS)}")
        if not self.params:
            raise SpecError("at least one --param NAME=LO:HI is needed")
        names = [p.name for p in self.params]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise SpecError(f"--param {dup[0]} is given twice")
        if self.samples < 1:
            raise SpecError(f"--samples must be >= 1, got {self.samples}")
        if self.seeds < 1:
            raise SpecError(f"--seeds must be >= 1, got {self.seeds}")
        if self.runner not in RUNNERS:
            raise SpecError(f"unknown runner {self.runner!r}; known: {', '.join(RUNNERS)}")
        if self.design not in DESIGNS:
            raise SpecError(f"unknown design {self.design!r}; known: {', '.join(DESIGNS)}")
        if self.hold_s is not None and not (math.isfinite(self.hold_s) and self.hold_s > 0):
            raise SpecError(f"--hold must be a positive number of seconds, got {self.hold_s}")
        if self.runner == "sim" and (self.faults or self.imu != "default"):
            raise SpecError("--runner sim has no CAN bus and no IMU emulator: --fault and --imu need --runner run")

    @property
    def ordered(self) -> tuple[ParamRange, ...]:
        """The ranges in FIELDS order: the order of the --param flags does not change the design."""
        order = list(FIELDS)
        return tuple(sorted(self.params, key=lambda p: order.index(p.name)))

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.ordered]

    def unit_points(self):
        """(samples, d) points in [0, 1)^d: the seeded design before scaling."""
        from scipy.stats import qmc

        d = len(self.params)
        if self.design == "sobol":
            eng = qmc.Sobol(d, scramble=True, seed=self.design_seed)
            with warnings.catch_warnings():  # balance wants 2^m points; a prefix is still a valid design
                warnings.simplefilter("ignore", UserWarning)
                return eng.random(self.samples)
        return qmc.LatinHypercube(d, scramble=True, seed=self.design_seed).random(self.samples)

    def runs(self) -> list[RunSpec]:
        """Every run of the campaign, design point by design point, seeds 0..K-1; duplicates (same key) once."""
        out, seen = [], set()
        for i, x in enumerate(self.unit_points()):
            plant = tuple((p.name, p.at(xi)) for p, xi in zip(self.ordered, x))
            for s in range(self.seeds):
                r = RunSpec(self.scenario, self.runner, s, plant, sample=i, hold_s=self.hold_s, imu=self.imu,
                            faults=self.faults, controller=self.controller)
                if r.key not in seen:
                    seen.add(r.key)
                    out.append(r)
        return out

    def describe(self) -> dict:
        """The campaign as plain data (summary.json), enough to rerun it."""
        return {"scenario": self.scenario, "params": {p.name: [p.lo, p.hi] for p in self.ordered},
                "samples": self.samples, "seeds": self.seeds, "runner": self.runner, "design": self.design,
                "design_seed": self.design_seed, "hold_s": self.hold_s, "imu": self.imu,
                "faults": list(self.faults), "controller": self.controller}


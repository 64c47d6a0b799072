"""The UKF's tuning: Q, R, priors and numerics, read from ukf_tuning.toml and checked.

Its own module because reading and checking the file is a job of its own (a bad file is one
TuningError naming the key), shared by both backends and by the tests that try other tunings."""
from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10 (pyproject: tomli there)
    import tomli as tomllib


class TuningError(ValueError):
    """The tuning file is missing a key or has a value out of range."""


@dataclass(frozen=True)
class UkfTuning:
    """Q, R, priors and numerics; see ukf_tuning.toml for the reasoning behind each number."""

    alpha: float
    beta: float
    kappa: float
    q_u: float
    q_v: float
    q_r: float
    force_error: float
    torque_error: float
    force_error_time: float
    q_gyro_bias: float
    q_accel_bias: float
    grip_enabled: bool
    grip_tau: float
    grip_std: float
    grip_min: float
    grip_max: float
    dist_enabled: bool
    dist_tau: float
    dist_std_r: float
    dist_std_u: float
    r_gyro: float
    r_accel_x: float
    r_accel_y: float
    r_wheel: float
    p0_u: float
    p0_v: float
    p0_r: float
    p0_gyro_bias: float
    p0_accel_bias: float
    p0_grip: float
    p0_dist_r: float
    p0_dist_u: float
    scheme: str
    max_substep: float
    max_substeps: int
    stiff_z: float
    model_v_eps: float
    min_speed_beta: float
    eig_floor: float
    max_abs_speed: float
    max_abs_yaw: float

    _TOML_MAP = {
        "sigma_points": {"alpha": "alpha", "beta": "beta", "kappa": "kappa"},
        "process": {"u": "q_u", "v": "q_v", "r": "q_r", "force_error": "force_error",
                    "torque_error": "torque_error",
                    "force_error_time": "force_error_time", "gyro_bias": "q_gyro_bias",
                    "accel_bias": "q_accel_bias"},
        "grip": {"enabled": "grip_enabled", "tau": "grip_tau", "std": "grip_std",
                 "min": "grip_min", "max": "grip_max"},
        "disturbance": {"enabled": "dist_enabled", "tau": "dist_tau", "yaw": "dist_std_r", "longitudinal": "dist_std_u"},
        "measurement": {"gyro": "r_gyro", "accel_x": "r_accel_x", "accel_y": "r_accel_y",
                        "wheel": "r_wheel"},
        "initial": {"u": "p0_u", "v": "p0_v", "r": "p0_r", "gyro_bias": "p0_gyro_bias",
                    "accel_bias": "p0_accel_bias", "grip": "p0_grip",
                    "disturbance_yaw": "p0_dist_r", "disturbance_longitudinal": "p0_dist_u"},
        "numerics": {"scheme": "scheme", "max_substeps": "max_substeps", "stiff_z": "stiff_z",
                     "model_v_eps": "model_v_eps", "max_substep": "max_substep", "min_speed_beta": "min_speed_beta",
                     "eig_floor": "eig_floor", "max_abs_speed": "max_abs_speed",
                     "max_abs_yaw": "max_abs_yaw"},
    }

    def __post_init__(self):
        for name in self.__dataclass_fields__:
            if name.startswith("_"):
                continue
            val = getattr(self, name)
            if name in ("grip_enabled", "dist_enabled"):
                if not isinstance(val, bool):
                    raise TuningError(f"{'grip' if name == 'grip_enabled' else 'disturbance'}.enabled "
                                      "must be true or false")
                continue
            if name == "scheme":
                if val not in ("euler", "rk2", "rk4"):
                    raise TuningError(f"numerics.scheme must be euler, rk2 or rk4, got {val!r}")
                continue
            if not isinstance(val, (int, float)) or not math.isfinite(val):
                raise TuningError(f"tuning value {name} must be a finite number, got {val!r}")
            if name not in ("beta", "kappa") and val < 0:
                raise TuningError(f"tuning value {name} must be >= 0, got {val!r}")
        for name in ("alpha", "force_error_time", "grip_tau", "grip_std", "r_gyro", "r_accel_x", "r_accel_y", "r_wheel",
                     "p0_u", "p0_v", "p0_r", "p0_gyro_bias", "p0_accel_bias", "p0_grip", "dist_tau", "dist_std_r", "dist_std_u",
                     "p0_dist_r", "p0_dist_u",
                     "max_substep", "stiff_z", "max_substeps"):
            if getattr(self, name) <= 0:
                raise TuningError(f"tuning value {name} must be > 0")
        if not self.grip_min < 1.0 < self.grip_max:
            raise TuningError("grip.min < 1 < grip.max is required")

    @classmethod
    def from_dict(cls, d: dict) -> "UkfTuning":
        kw = {}
        unknown = set(d) - set(cls._TOML_MAP)
        if unknown:
            raise TuningError(f"tuning: unknown section(s) {', '.join(sorted(unknown))}")
        for section, keys in cls._TOML_MAP.items():
            sec = d.get(section)
            if not isinstance(sec, dict):
                raise TuningError(f"tuning: missing section [{section}]")
            unknown = set(sec) - set(keys)
            if unknown:
                raise TuningError(f"tuning: unknown key(s) in [{section}]: {', '.join(sorted(unknown))}")
            for key, attr in keys.items():
                if key not in sec:
                    raise TuningError(f"tuning: missing key {section}.{key}")
                kw[attr] = sec[key]
        return cls(**kw)

    @classmethod
    def from_toml(cls, path: str | Path) -> "UkfTuning":
        try:
            with open(path, "rb") as fh:
                return cls.from_dict(tomllib.load(fh))
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise TuningError(f"cannot read tuning file {path}: {exc}") from exc

    @classmethod
    def default(cls) -> "UkfTuning":
        """The tuning shipped in vehicle_agent/estimation/ukf_tuning.toml."""
        try:
            text = resources.files(__package__).joinpath("ukf_tuning.toml").read_text()
        except OSError as exc:
            raise TuningError(
                f"the packaged ukf_tuning.toml is missing ({exc}); is 'estimation/*.toml' in the "
                "vehicle_agent package-data?") from exc
        return cls.from_dict(tomllib.loads(text))

    def with_(self, **kw) -> "UkfTuning":
        from dataclasses import replace
        return replace(self, **kw)

"""Vehicle profiles: a built-in name (`sim`, `hardware`) or a TOML file describing one real car.

A profile file is what `hil fit --out` writes and what every `--profile`
accepts (DESIGN.md, "Cars that differ from the model"):

    name = "car0-2026-12-17"          # goes into logs as the profile name
    base = "sim"                      # built-in profile the fields override
    eqmap = "car0.eqmap.npz"          # optional: equilibrium map for this car (relative to the file); matched
                                      # to the car's physics when a plan first reads it (eqmap.map_for)
    [params]                          # physical fields of VehicleParams, checked against params.FIELDS
    mu = 0.78
    C_alpha = 41.2
    [provenance]                      # free-form: the logs and the fit's figures
    logs = ["sysid.mcap"]

Anything else (an unknown key or field, a non-number, a value outside the
field table) is a ProfileError with one line, raised before anything is built.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Optional

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from .params import FIELDS, PROFILES, ParamError, VehicleParams, check_field, physical_dict

TOP_KEYS = ("name", "base", "eqmap", "params", "provenance")


class ProfileError(ValueError):
    """A profile name or file that cannot be used: missing, unreadable, unknown field, bad value."""


@dataclass(frozen=True)
class Profile:
    params: VehicleParams
    base: str = "sim"
    overrides: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)
    path: Optional[Path] = None
    eqmap: Optional[Path] = None


def is_file_spec(spec: str) -> bool:
    return spec not in PROFILES and (spec.endswith(".toml") or "/" in spec or Path(spec).exists())


def load_profile(spec: str) -> Profile:
    """A built-in profile by name, else a TOML profile file."""
    if spec in PROFILES:
        return Profile(PROFILES[spec], base=spec)
    if not is_file_spec(spec):
        raise ProfileError(f"unknown vehicle profile {spec!r}; known: {', '.join(PROFILES)}, or a .toml file")
    path = Path(spec)
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except FileNotFoundError:
        raise ProfileError(f"profile file {spec} does not exist") from None
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise ProfileError(f"profile file {spec}: {e}") from None
    return profile_from_dict(doc, path)


def profile_from_dict(doc: dict[str, Any], path: Optional[Path] = None) -> Profile:
    where = f"profile file {path}" if path else "profile"
    extra = sorted(set(doc) - set(TOP_KEYS))
    if extra:
        raise ProfileError(f"{where}: unknown keys {', '.join(extra)}; allowed: {', '.join(TOP_KEYS)}")
    base = doc.get("base", "sim")
    if base not in PROFILES:
        raise ProfileError(f"{where}: base {base!r} is not a built-in profile ({', '.join(PROFILES)})")
    over = doc.get("params", {})
    if not isinstance(over, dict):
        raise ProfileError(f"{where}: [params] must be a table of NAME = number")
    try:
        checked = {k: check_field(k, v) for k, v in over.items()}
    except ParamError as e:
        raise ProfileError(f"{where}: {e}") from None
    name = doc.get("name", path.stem if path else base)
    if not isinstance(name, str) or not name:
        raise ProfileError(f"{where}: name must be a non-empty string")
    prov = doc.get("provenance", {})
    if not isinstance(prov, dict):
        raise ProfileError(f"{where}: [provenance] must be a table")
    eq = doc.get("eqmap")
    eq_path = None
    if eq is not None:
        if not isinstance(eq, str):
            raise ProfileError(f"{where}: eqmap must be a path string")
        eq_path = (path.parent / eq) if path else Path(eq)
    params = replace(PROFILES[base], name=name, **checked)
    if eq_path is not None:
        _register_map(eq_path, params, where)
    return Profile(params, base=base, overrides=checked, provenance=prov, path=path, eqmap=eq_path)


_MAP_PATHS: dict[VehicleParams, Path] = {}


def _register_map(path: Path, params: VehicleParams, where: str) -> None:
    """Remember the profile's equilibrium map for this car; eqmap.map_for(params) loads (and checks) it.

    Only the file's existence is checked here: profiles imports nothing of eqmap (eqmap's own command line
    reads profiles), so the map is read and matched to the car's physics when a plan first needs it.
    """
    if not path.is_file():
        raise ProfileError(f"{where}: eqmap {path} does not exist")
    _MAP_PATHS[params] = path


def map_path(params: VehicleParams) -> Optional[Path]:
    """The equilibrium map a loaded profile file named for this car, if any."""
    return _MAP_PATHS.get(params)


def resolve(spec: str) -> VehicleParams:
    """The VehicleParams of a profile name or file (ProfileError on anything unusable)."""
    return load_profile(spec).params


def profile_dict(params: VehicleParams, base: str = "sim", provenance: Optional[dict] = None,
                 eqmap: Optional[str] = None) -> dict[str, Any]:
    """The TOML document of a profile: only the fields that differ from `base`."""
    ref = physical_dict(PROFILES[base])
    cur = physical_dict(params)
    doc: dict[str, Any] = {"name": params.name, "base": base}
    if eqmap:
        doc["eqmap"] = eqmap
    doc["params"] = {k: cur[k] for k in FIELDS if cur[k] != ref[k]}
    if provenance:
        doc["provenance"] = provenance
    return doc


def write_profile(path: str | Path, params: VehicleParams, base: str = "sim", provenance: Optional[dict] = None,
                  eqmap: Optional[str] = None) -> Path:
    import tomli_w

    path = Path(path)
    data = tomli_w.dumps(profile_dict(params, base, provenance, eqmap))
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(data)
    tmp.replace(path)  # never a half-written profile
    return path

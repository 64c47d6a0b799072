"""argparse types for the car's physical description: one field, NAME=VALUE, a profile name or file.

The bounds are params.FIELDS (the one table next to VehicleParams); these
functions only turn its ParamError / ProfileError into argparse's error, so a
bad --plant / --param / --profile stops the command line with one line and
exit 2 before anything is built. Generic values (rates, seeds, paths) are in
protocol/argtypes.py.
"""
from __future__ import annotations

import argparse


def field_assignment(text: str) -> tuple[str, float]:
    """NAME=VALUE of a physical field (--plant, --param), checked against params.FIELDS."""
    from .params import ParamError, parse_assignment

    try:
        return parse_assignment(text)
    except ParamError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def field_value(name: str):
    """The type of an alias flag for one field (--plant-mu, --plant-calpha): the same check as NAME=VALUE."""
    def conv(text: str) -> float:
        from .params import ParamError, check_field

        try:
            return check_field(name, float(text))
        except ParamError as e:
            raise argparse.ArgumentTypeError(str(e)) from None
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}={text!r}: not a number") from None
    conv.__name__ = name
    return conv


def profile(text: str):
    """--profile NAME|FILE.toml -> VehicleParams (a bad profile file stops the command line)."""
    from .profiles import ProfileError, resolve

    try:
        return resolve(text)
    except ProfileError as e:
        raise argparse.ArgumentTypeError(str(e)) from None

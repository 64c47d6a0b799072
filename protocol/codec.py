"""The JSON codec under protocol.messages: msgspec's encoder, its error texts, and the non-finite rule.

msgspec writes NaN and +-inf as null and has no switch to refuse them, so
the rule "NaN only where nullable, inf nowhere" (protocol.messages) is
checked here: only when the encoded bytes contain "null" (a memchr-speed
scan), by walking the value with its msgspec type info. A message without
None/NaN values pays nothing else.
"""
import math
import re
from typing import Any, Optional

import msgspec
import msgspec.inspect as _mi


class MessageError(ValueError):
    """A message could not be encoded or decoded; .reason is one line."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


def _enc_hook(obj: Any) -> Any:
    """numpy arrays and scalars (np.float32, np.int64, np.bool_ ...) -> Python values; anything else is an error."""
    tolist = getattr(obj, "tolist", None)
    if tolist is not None:
        return tolist()
    raise TypeError(f"cannot encode {type(obj).__name__} as JSON")


_ENCODER = msgspec.json.Encoder(enc_hook=_enc_hook)
encode_json = _ENCODER.encode  # value -> compact JSON bytes, no checks
_ANY_DECODER = msgspec.json.Decoder()


def nonfinite_path(v: Any, path: str = "") -> Optional[str]:
    """Where in a free-form JSON value a non-finite float sits (None: nowhere)."""
    if isinstance(v, float):
        return None if math.isfinite(v) else path
    if isinstance(v, dict):
        items: Any = v.items()
    elif isinstance(v, (list, tuple)):
        items = enumerate(v)
    elif hasattr(v, "tolist"):
        return nonfinite_path(v.tolist(), path)
    else:
        return None
    for k, x in items:
        p = nonfinite_path(x, f"{path}[{k!r}]")
        if p is not None:
            return p
    return None


def dumps(obj: Any) -> bytes:
    """Compact JSON bytes of a JSON-native value (dicts of Foxglove messages, ...).

    ValueError for a non-finite float (msgspec would write null), TypeError
    for a value JSON cannot hold -- the errors json.dumps(allow_nan=False) gave.
    """
    data = encode_json(obj)
    if b"null" in data:  # a None, or a NaN/inf written as null
        p = nonfinite_path(obj)
        if p is not None:
            raise ValueError(f"non-finite float at {p or 'top level'}")
    return data


def parse_json(payload: Any, what: str = "message") -> Any:
    """bytes -> JSON value with one-line MessageErrors for every kind of garbage."""
    try:
        return _ANY_DECODER.decode(payload)
    except msgspec.DecodeError as e:
        raise MessageError(f"{what}: not JSON ({e})") from None
    except TypeError:
        raise MessageError(f"{what}: payload must be bytes or str, got {type(payload).__name__}") from None


_MISSING_FIELD = re.compile(r"^Object missing required field `([^`]*)`")


def validation_reason(name: str, e: msgspec.ValidationError) -> str:
    """'Expected `int` >= 0 - at `$.t_ns`' -> 'drift.TorqueCmd.t_ns: Expected `int` >= 0'."""
    text, _, at = str(e).partition(" - at `$")
    path = at.rstrip("`")
    miss = _MISSING_FIELD.match(text)
    if miss:
        path, text = f"{path}.{miss.group(1)}", "missing required field"
    return f"{name}{path}: {text}".replace("\n", " ")


#

def _nullable(t: Any) -> tuple[Any, bool]:
    if isinstance(t, _mi.Metadata):
        t = t.type
    if isinstance(t, _mi.UnionType):
        rest = [x for x in t.types if not isinstance(x, _mi.NoneType)]
        inner = rest[0] if len(rest) == 1 else _mi.AnyType()
        if isinstance(inner, _mi.Metadata):
            inner = inner.type
        return inner, len(rest) != len(t.types)
    return t, False


def check_value(t: Any, v: Any, path: str = "") -> Optional[str]:
    """The first broken non-finite/None rule in value v of msgspec type info t, as "path: reason"; None if none."""
    t, nullable = _nullable(t)
    if v is None:
        return None if nullable or isinstance(t, _mi.AnyType) else f"{path}: None in a non-nullable field"
    if hasattr(v, "tolist") and not isinstance(v, (float, int)):
        v = v.tolist()
    if isinstance(v, float):
        if math.isfinite(v) or (nullable and v != v):
            return None
        return f"{path}: non-finite float {v!r}" + ("" if nullable else " in a non-nullable field")
    if isinstance(t, (_mi.ListType, _mi.TupleType, _mi.VarTupleType)) and isinstance(v, (list, tuple)):
        item = t.item_type if not isinstance(t, _mi.TupleType) else _mi.AnyType()
        for i, x in enumerate(v):
            bad = check_value(item, x, f"{path}[{i}]")
            if bad:
                return bad
    elif isinstance(t, _mi.DictType) and isinstance(v, dict):
        for k, x in v.items():
            bad = check_value(t.value_type, x, f"{path}[{k!r}]")
            if bad:
                return bad
    elif isinstance(t, _mi.StructType) and isinstance(v, msgspec.Struct):
        for f in t.fields:
            bad = check_value(f.type, getattr(v, f.name), f"{path}.{f.name}")
            if bad:
                return bad
    elif isinstance(t, _mi.AnyType):
        p = nonfinite_path(v)
        if p is not None:
            return f"{path}{p}: non-finite float"
    return None

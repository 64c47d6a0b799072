"""The JSON codec under protocol.messages: msgspec's encoder, its error texts, and the non-finite rule.

msgspec writes NaN and +-inf as null and has no switch to refuse them, so
the rule "NaN only where nullable, inf nowhere" (protocol.messages) is
checked here: only when the encoded bytes contain "null" (a memchr-speed
scan), by walking the value with its msgspec type info. A message without
None/NaN values pays nothing else.
"""
import math
import operator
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


_INF = math.inf


class NullPlan:
    """What "null" in a message's bytes may hide, found cheaply (built once per message class).

    Fast path: each None or NaN in a nullable field is one null token; when
    the bytes hold exactly that many "null"s, none is a NaN/inf/None where
    the rules forbid it (a string containing "null" only adds tokens, and
    sends the message down the checked path). Checked path: a null where
    the schema has none makes the typed decoder fail (one msgspec decode),
    and inf in a nullable field (written as null too) is looked for with
    ``inf in values``. Free-form (Any) fields and nested nullables take the
    full walk, check_value, which also names the field for the error.
    """

    def __init__(self, info: Any):
        self.info = info
        nullable, self.inf_fields, self.lists = [], [], []
        self.walk = False
        simple = (_mi.FloatType, _mi.IntType, _mi.StrType, _mi.BoolType, _mi.LiteralType)
        omits = info.cls.__struct_config__.omit_defaults
        for f in info.fields:
            t, null = _nullable(f.type)
            if null and isinstance(t, simple):
                if not (omits and f.default is None):  # a None left out of the JSON is no null token
                    nullable.append(f.name)
                self.inf_fields.append(f.name)  # whatever its type says, an inf put there is written as null
            elif isinstance(t, _mi.ListType) and isinstance(_nullable(t.item_type)[0], simple):
                if _nullable(t.item_type)[1]:
                    self.lists.append(f.name)
            elif isinstance(t, _mi.DictType) and isinstance(_nullable(t.value_type)[0], simple):
                self.walk = self.walk or _nullable(t.value_type)[1]
            elif isinstance(t, _mi.StructType):
                self.walk = self.walk or not all(isinstance(_nullable(g.type)[0], simple) and not _nullable(g.type)[1]
                                                 for g in t.fields)
            elif not isinstance(t, simple):
                self.walk = True
        self._get = (lambda m: ()) if not nullable else (
            (lambda m, n=nullable[0]: (getattr(m, n),)) if len(nullable) == 1 else operator.attrgetter(*nullable))

    def broken(self, msg: Any, data: bytes, decoder: Any) -> Optional[str]:
        """"path: reason" of the first broken non-finite/None rule in msg (encoded as data), or None."""
        if self.walk:
            return check_value(self.info, msg)
        vals = list(self._get(msg))
        for n in self.lists:
            v = getattr(msg, n)
            vals.extend(v if isinstance(v, list) else [0.0])  # an array: never a None, so the checked path
        nulls = data.count(b"null")
        legit = vals.count(None)
        if legit < nulls:
            legit += sum(1 for v in vals if v != v)  # NaN (None != None is False)
        if legit == nulls:
            return None
        try:
            decoder.decode(data)
        except msgspec.ValidationError:
            return check_value(self.info, msg)  # names the field (None: a bound, which decode checks)
        vals = [getattr(msg, n) for n in self.inf_fields]
        for n in self.lists:
            vals.extend(getattr(msg, n))
        return check_value(self.info, msg) if (_INF in vals or -_INF in vals) else None

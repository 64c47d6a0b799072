"""Telemetry and command messages: dataclasses, JSON encoding, JSON Schemas.

One definition per message: the dataclass fields (type hints plus a little
metadata: unit, range, array length) are compiled once, at import, into an
encoder, a validating decoder and a JSON Schema. So the wire format, the
checks and the schema that Foxglove and `mcap` tools see cannot drift apart.

Encoding rules (the logs and every consumer depend on them):

- Compact UTF-8 JSON (no spaces, ASCII-only), fields in dataclass order, so
  the same message always encodes to the same bytes.
- Floats are JSON numbers written with Python's shortest round-trip repr.
  Ints are JSON integers; a float field also accepts an integer on decode.
- Non-finite floats never appear on the wire. NaN means "not available" and
  is encoded as ``null`` -- allowed only in fields whose schema says
  nullable (estimator outputs, dead-reckoned pose, ...); in Python a null
  field reads back as ``None``, not NaN. NaN in a non-nullable field, or
  +-inf anywhere, is an encode error (MessageError). On decode, ``NaN`` /
  ``Infinity`` tokens and overflowing literals (1e999) are rejected.
- Unknown extra fields are ignored on decode (a newer sender may add
  fields); missing required fields, wrong JSON types, out-of-range values,
  wrong array lengths and unknown enum values raise MessageError.
- Fields marked "omitted when default" (the CAN frame flags, the command
  reply's request id) are left out of the JSON when at their default.

Every message carries ``t_ns`` (sender monotonic clock, ns) and ``seq``
(per-stream sequence number of the sender), both non-negative integers.
"""
from __future__ import annotations

import dataclasses
import json
import math
import operator
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar, Literal, Optional, Union

from protocol import keys

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
SCHEMA_ENCODING = "jsonschema"  # MCAP well-known schema encoding
MESSAGE_ENCODING = "json"  # MCAP well-known message encoding

UINT32_MAX = 2**32 - 1
INT64_MAX = 2**63 - 1


class MessageError(ValueError):
    """A message could not be encoded or decoded; .reason is one line."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


class _Bad(Exception):
    """Internal: a field value is wrong; carries the path relative to the field."""

    def __init__(self, reason: str, path: str = ""):
        self.reason = reason
        self.path = path


# --- field declaration ----------------------------------------------------

def fld(
    desc: str = "",
    *,
    unit: Optional[str] = None,
    min: Optional[float] = None,
    max: Optional[float] = None,
    length: Optional[int] = None,
    default: Any = dataclasses.MISSING,
    default_factory: Any = dataclasses.MISSING,
    omit_default: bool = False,
    item_min: Optional[float] = None,
    item_max: Optional[float] = None,
    memo: bool = False,
):
    """A message field: the type comes from the annotation, the rest from here.

    min/max bound a scalar (or, for arrays, item_min/item_max bound items);
    length fixes an array's length; omit_default leaves the field out of the
    JSON when it equals its default (needs a default). memo (float fields
    and float arrays): the fast encoder looks the number's text up in a
    small shared table first -- for values that recur (references, torques
    logged twice per period, a pose that repeats the truth's X/Y), since
    float repr is most of an encoder's time. Wire bytes are unaffected.
    """
    meta = {
        "desc": desc, "unit": unit, "min": min, "max": max, "length": length,
        "omit_default": omit_default, "item_min": item_min, "item_max": item_max, "memo": memo,
    }
    kw: dict[str, Any] = {"metadata": meta}
    if default is not dataclasses.MISSING:
        kw["default"] = default
    if default_factory is not dataclasses.MISSING:
        kw["default_factory"] = default_factory
    return field(**kw)


def _jtype(v: Any) -> str:
    """The JSON-ish name of a value's type, for error messages."""
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "boolean"
    if isinstance(v, int):
        return "integer"
    if isinstance(v, float):
        return "number"
    if isinstance(v, str):
        return "string"
    if isinstance(v, list):
        return "array"
    if isinstance(v, dict):
        return "object"
    return type(v).__name__


def _fmt(x: Any) -> str:
    return repr(x) if not isinstance(x, str) else repr(x[:40])


# --- compilers: type hint + metadata -> (enc, dec, schema) ---------------
#
# enc: Python value (may be numpy, tuple, ...) -> JSON-native value, checked.
# dec: JSON value -> Python value, checked. Both raise _Bad.

class Codec(typing.NamedTuple):
    """How one field (or array item) is encoded, decoded and described.

    enc/dec are the checked slow paths (conversions and error messages);
    fast is an inline expression over "{v}" that is true when the value is
    already wire-ready, so the compiled struct code skips the call. consts
    holds the names that expression uses. emit writes the source of the
    byte-exact JSON text encoder (see _Emit); None: this field type has
    none, its messages always take the checked path.
    """

    enc: Callable[[Any], Any]
    dec: Callable[[Any], Any]
    schema: dict
    fast: Optional[str] = None
    consts: dict = {}
    emit: Optional[Callable[["_Emit", str], tuple[list[str], str]]] = None


_INF = math.inf
_uid_counter = [0]


def _uid(prefix: str) -> str:
    _uid_counter[0] += 1
    return f"_{prefix}{_uid_counter[0]}"


def _bounds_expr(lo: Optional[float], hi: Optional[float], as_float: bool) -> str:
    if as_float:
        lo_s = f"{float(lo)!r} <=" if lo is not None else "-_INF <"
        hi_s = f"<= {float(hi)!r}" if hi is not None else "< _INF"
        return f"{lo_s} {{v}} {hi_s}"
    parts = []
    if lo is not None:
        parts.append(f"{int(lo)} <= {{v}}")
    if hi is not None:
        parts.append(f"{{v}} <= {int(hi)}")
    return " and ".join(parts)


def _nullable_expr(expr: str, nullable: bool) -> str:
    return f"({{v}} is None or ({expr}))" if nullable else f"({expr})"


# --- fast text encoders ---------------------------------------------------
#
# Each message class also gets a generated encode() that writes the JSON text
# itself (one f-string) instead of building the wire dict and running
# json's encoder over it. It accepts only values the checked path would pass
# through unchanged (exact float/int/str/bool/None, lists or tuples of them,
# the exact nested class) -- plus numpy float64, which the checked path
# turns into the same float -- and emits exactly the text json.dumps writes
# for them: float.__repr__ / int.__repr__ for numbers (what json's C encoder
# calls), json's own encode_basestring_ascii for strings. Anything else
# (NaN, inf, a bound exceeded, a numpy array, a wrong type ...) makes it
# return the checked path's result, errors included. tests/test_messages.py
# compares the two on many random and edge values.

from json.encoder import encode_basestring_ascii as _ascii_str  # noqa: E402  (the C function json uses)


class _NotYet:
    """Stands in for numpy.float64 in the generated code until one is seen (no numpy import here)."""


_FAST_NS: list[dict] = []  # namespaces of the generated encoders (to learn numpy.float64 into)


def _learn_float_type(c: type) -> None:
    """Let the fast encoders accept this float subclass (numpy.float64) like a float."""
    for ns in _FAST_NS:
        ns["_F64"] = c


class _Emit:
    """Source builder for the fast encoders.

    A codec's emit(E, v) returns (lines, expr): statements that check the
    local variable v (and may rebind it, e.g. float64 -> float) and execute
    E.FAIL when the value is not wire-ready, then expr, an f-string
    replacement field body ("v!r", "_t3") that yields the value's JSON text.
    """

    FAIL = "return _FAIL_"

    def __init__(self, ns: dict):
        self.ns = ns
        self.n = 0

    def tmp(self) -> str:
        self.n += 1
        return f"_t{self.n}"

    def const(self, value: Any) -> str:
        self.n += 1
        name = f"_k{self.n}"
        self.ns[name] = value
        return name


def _fstring(parts: list[tuple[bool, str]]) -> str:
    """f-string source from (is_expr, text) parts; literal text is JSON punctuation and key names."""
    out = []
    for is_expr, text in parts:
        if is_expr:
            out.append("{" + text + "}")
        else:
            if any(c in text for c in "'\\\n"):
                raise TypeError(f"cannot put {text!r} in generated source")
            out.append(text.replace("{", "{{").replace("}", "}}"))
    return "f'" + "".join(out) + "'"


def _indent(lines: list[str], n: int = 1) -> list[str]:
    return ["    " * n + s for s in lines]


def _with_null(emit, nullable: bool):
    """Wrap a non-nullable emitter: None -> null first."""
    if emit is None or not nullable:
        return emit

    def e(E: _Emit, v: str):
        lines, expr = emit(E, v)
        o = E.tmp()
        return [f"if {v} is None:", f"    {o} = 'null'", "else:", *_indent(lines),
                f"    {o} = {_fstring([(True, expr)])}"], o

    return e


_MEMO: dict[float, str] = {}  # nonzero finite float -> repr (see fld(memo=...))
_MEMO_MAX = 2048


def _memo_repr(x: float) -> str:
    """repr(x), remembered for nonzero x (0.0 and -0.0 compare equal but print differently).

    Equal nonzero finite floats are the same double, so a hit is exactly
    repr(x). The table is bounded: emptied when full (values that do not
    recur just cycle through it).
    """
    s = x.__repr__()
    if x:
        if len(_MEMO) >= _MEMO_MAX:
            _MEMO.clear()
        _MEMO[x] = s
    return s


def _number(nullable: bool, lo: Optional[float], hi: Optional[float], memo: bool = False) -> Codec:
    def check_range(x: float) -> float:
        if lo is not None and x < lo:
            raise _Bad(f"{x!r} is below the minimum {lo!r}")
        if hi is not None and x > hi:
            raise _Bad(f"{x!r} is above the maximum {hi!r}")
        return x

    def enc(v: Any) -> Optional[float]:
        if v.__class__ is float:
            x = v
        elif v is None:
            if nullable:
                return None
            raise _Bad("expected a number, got None (this field is not nullable)")
        elif isinstance(v, (bool, str, bytes)):
            raise _Bad(f"expected a number, got {type(v).__name__}")
        else:
            try:
                x = float(v)
            except (TypeError, ValueError, OverflowError):
                raise _Bad(f"expected a number, got {type(v).__name__}") from None
            c = v.__class__
            if c.__name__ == "float64" and c.__module__ == "numpy" and _FAST_NS and _FAST_NS[0]["_F64"] is not c:
                _learn_float_type(c)
        if not -_INF < x < _INF:
            if x != x and nullable:
                return None
            raise _Bad(f"non-finite float {x!r}" + ("" if nullable else " in a non-nullable field"))
        return check_range(x)

    def dec(v: Any) -> Optional[float]:
        c = v.__class__
        if c is float:
            x = v
        elif c is int:
            try:
                x = float(v)
            except OverflowError:
                raise _Bad("integer too large for a float") from None
        elif v is None and nullable:
            return None
        else:
            raise _Bad(f"expected {'number or null' if nullable else 'number'}, got {_jtype(v)}")
        if not -_INF < x < _INF:
            raise _Bad(f"non-finite number {x!r}")
        return check_range(x)

    schema: dict[str, Any] = {"type": ["number", "null"] if nullable else "number"}
    if lo is not None:
        schema["minimum"] = lo
    if hi is not None:
        schema["maximum"] = hi
    fast = _nullable_expr("{v}.__class__ is float and " + _bounds_expr(lo, hi, True), nullable)
    bounds = _bounds_expr(lo, hi, True)

    def emit(E: _Emit, v: str):
        lines = [f"if {v}.__class__ is not float:",
                 f"    if {v}.__class__ is not _F64: {E.FAIL}",
                 f"    {v} = _float({v})",
                 f"if not ({bounds.format(v=v)}): {E.FAIL}"]
        if not memo:
            return lines, f"{v}!r"
        o = E.tmp()
        return lines + [f"{o} = _MEMO.get({v}) or _memo_repr({v})"], o

    return Codec(enc, dec, schema, fast, emit=_with_null(emit, nullable))


def _integer(nullable: bool, lo: Optional[float], hi: Optional[float]) -> Codec:
    def check_range(x: int) -> int:
        if lo is not None and x < lo:
            raise _Bad(f"{x!r} is below the minimum {lo!r}")
        if hi is not None and x > hi:
            raise _Bad(f"{x!r} is above the maximum {hi!r}")
        return x

    def enc(v: Any) -> Optional[int]:
        if v.__class__ is int:
            return check_range(v)
        if v is None and nullable:
            return None
        if isinstance(v, bool) or v is None:
            raise _Bad(f"expected an integer, got {type(v).__name__}")
        try:
            x = operator.index(v)  # int subclasses, numpy integers; not floats
        except TypeError:
            raise _Bad(f"expected an integer, got {type(v).__name__}") from None
        return check_range(int(x))

    def dec(v: Any) -> Optional[int]:
        if v.__class__ is int:
            return check_range(v)
        if v is None and nullable:
            return None
        raise _Bad(f"expected {'integer or null' if nullable else 'integer'}, got {_jtype(v)}")

    schema: dict[str, Any] = {"type": ["integer", "null"] if nullable else "integer"}
    if lo is not None:
        schema["minimum"] = int(lo)
    if hi is not None:
        schema["maximum"] = int(hi)
    b = _bounds_expr(lo, hi, False)
    fast = _nullable_expr("{v}.__class__ is int" + (f" and {b}" if b else ""), nullable)

    def emit(E: _Emit, v: str):
        bad = f"{v}.__class__ is not int" + (f" or not ({b.format(v=v)})" if b else "")
        return [f"if {bad}: {E.FAIL}"], f"{v}!r"

    return Codec(enc, dec, schema, fast, emit=_with_null(emit, nullable))


def _boolean(nullable: bool) -> Codec:
    def enc(v: Any) -> Optional[bool]:
        if v is True or v is False:
            return v
        if v is None and nullable:
            return None
        if type(v).__name__ == "bool_":  # numpy.bool_
            return bool(v)
        raise _Bad(f"expected a bool, got {type(v).__name__}")

    def dec(v: Any) -> Optional[bool]:
        if v is True or v is False or (v is None and nullable):
            return v
        raise _Bad(f"expected boolean, got {_jtype(v)}")

    schema = {"type": ["boolean", "null"] if nullable else "boolean"}

    def emit(E: _Emit, v: str):
        o = E.tmp()
        return [f"if {v} is True:", f"    {o} = 'true'", f"elif {v} is False:", f"    {o} = 'false'",
                "else:", f"    {E.FAIL}"], o

    return Codec(enc, dec, schema, _nullable_expr("{v} is True or {v} is False", nullable),
                 emit=_with_null(emit, nullable))


def _string(nullable: bool, choices: Optional[tuple[str, ...]]) -> Codec:
    allowed = frozenset(choices) if choices else None
    allowed_txt = "|".join(choices) if choices else ""

    def check(v: Any, jt: Callable[[Any], str]) -> Optional[str]:
        if isinstance(v, str):
            if allowed is not None and v not in allowed:
                raise _Bad(f"{_fmt(v)} is not one of {allowed_txt}")
            return str(v)
        if v is None and nullable:
            return None
        raise _Bad(f"expected {'string or null' if nullable else 'string'}, got {jt(v)}")

    def enc(v: Any) -> Optional[str]:
        return check(v, lambda x: type(x).__name__)

    def dec(v: Any) -> Optional[str]:
        return check(v, _jtype)

    schema: dict[str, Any] = {"type": ["string", "null"] if nullable else "string"}
    consts: dict = {}
    expr = "{v}.__class__ is str"
    if choices:
        schema["enum"] = list(choices) + ([None] if nullable else [])
        name = _uid("S")
        consts[name] = allowed
        expr += f" and {{v}} in {name}"

    def emit(E: _Emit, v: str):
        o = E.tmp()
        if choices:
            texts = E.const({c: _ascii_str(c) for c in choices})
            return [f"{o} = {texts}.get({v}) if {v}.__class__ is str else None",
                    f"if {o} is None: {E.FAIL}"], o
        return [f"if {v}.__class__ is not str: {E.FAIL}", f"{o} = _astr({v})"], o

    return Codec(enc, dec, schema, _nullable_expr(expr, nullable), consts, emit=_with_null(emit, nullable))


def _array(item: Codec, nullable: bool, length: Optional[int]) -> Codec:
    ienc, idec = item.enc, item.dec

    def slow_enc(v: Any) -> Optional[list]:
        if v is None:
            if nullable:
                return None
            raise _Bad("expected an array, got None")
        if isinstance(v, (str, bytes, dict)):
            raise _Bad(f"expected an array, got {type(v).__name__}")
        tolist = getattr(v, "tolist", None)  # numpy arrays -> Python scalars
        try:
            vals = tolist() if tolist is not None else list(v)
        except TypeError:
            raise _Bad(f"expected an array, got {type(v).__name__}") from None
        if not isinstance(vals, list):
            raise _Bad(f"expected an array, got a scalar {type(v).__name__}")
        if length is not None and len(vals) != length:
            raise _Bad(f"expected {length} elements, got {len(vals)}")
        out = []
        for i, x in enumerate(vals):
            try:
                out.append(ienc(x))
            except _Bad as e:
                raise _Bad(e.reason, f"[{i}]{e.path}") from None
        return out

    def slow_dec(v: Any) -> Optional[list]:
        if v.__class__ is not list:
            if v is None and nullable:
                return None
            raise _Bad(f"expected array, got {_jtype(v)}")
        if length is not None and len(v) != length:
            raise _Bad(f"expected {length} elements, got {len(v)}")
        out = []
        for i, x in enumerate(v):
            try:
                out.append(idec(x))
            except _Bad as e:
                raise _Bad(e.reason, f"[{i}]{e.path}") from None
        return out

    enc, dec = slow_enc, slow_dec
    if item.fast is not None:
        # Compiled fast path: a list of already wire-ready items passes
        # through untouched; anything else takes the checked slow path.
        ns = {"_INF": _INF, "_slow_enc": slow_enc, "_slow_dec": slow_dec, **item.consts}
        len_check = f" and len(v) == {length}" if length is not None else ""
        item_ok = item.fast.format(v="x")
        src = []
        for fn, slow in (("enc", "_slow_enc"), ("dec", "_slow_dec")):
            src += [
                f"def {fn}(v):",
                f"    if v.__class__ is list{len_check}:",
                "        for x in v:",
                f"            if not {item_ok}:",
                "                break",
                "        else:",
                "            return v",
                f"    return {slow}(v)",
            ]
        exec("\n".join(src), ns)
        enc, dec = ns["enc"], ns["dec"]

    schema: dict[str, Any] = {"type": ["array", "null"] if nullable else "array", "items": item.schema}
    if length is not None:
        schema["minItems"] = length
        schema["maxItems"] = length

    def emit(E: _Emit, v: str):
        # A tuple gives the same wire list as a list (slow_enc: list(v)).
        lines = [f"if {v}.__class__ is not list and {v}.__class__ is not tuple: {E.FAIL}"]
        o = E.tmp()
        if length:  # fixed length: unpacked, one f-string
            xs = [E.tmp() for _ in range(length)]
            lines += [f"if len({v}) != {length}: {E.FAIL}", f"{', '.join(xs)}, = {v}"]
            exprs = []
            for x in xs:
                ls, e = item.emit(E, x)
                lines += ls
                exprs.append(e)
            parts: list[tuple[bool, str]] = [(False, "[")]
            for j, e in enumerate(exprs):
                parts += [(False, "," if j else ""), (True, e)]
            lines.append(f"{o} = {_fstring(parts + [(False, ']')])}")
            return lines, o
        if length is not None:
            lines.append(f"if len({v}) != {length}: {E.FAIL}")
        x, acc = E.tmp(), E.tmp()
        ls, e = item.emit(E, x)
        lines += [f"{acc} = []", f"for {x} in {v}:", *_indent(ls), f"    {acc}.append({_fstring([(True, e)])})",
                  f"{o} = '[' + ','.join({acc}) + ']'"]
        return lines, o

    return Codec(enc, dec, schema, emit=_with_null(emit, nullable) if item.emit else None)


def _mapping(value: Optional[Codec], nullable: bool) -> Codec:
    """dict[str, X] (value codec) or dict[str, Any] (value=None: any JSON)."""

    def conv(v: Any, f: Optional[Callable[[Any], Any]], jt: Callable[[Any], str]) -> Optional[dict]:
        if not isinstance(v, dict):
            if v is None and nullable:
                return None
            raise _Bad(f"expected an object, got {jt(v)}")
        out = {}
        for k, x in v.items():
            if not isinstance(k, str):
                raise _Bad(f"object keys must be strings, got {type(k).__name__}")
            if f is None:
                out[k] = x
            else:
                try:
                    out[k] = f(x)
                except _Bad as e:
                    raise _Bad(e.reason, f"[{k!r}]{e.path}") from None
        return out

    venc = value.enc if value else None
    vdec = value.dec if value else None

    def enc(v: Any) -> Optional[dict]:
        return conv(v, venc, lambda x: type(x).__name__)

    def dec(v: Any) -> Optional[dict]:
        return conv(v, vdec, _jtype)

    schema: dict[str, Any] = {"type": ["object", "null"] if nullable else "object"}
    if value is not None:
        schema["additionalProperties"] = value.schema

    def emit_typed(E: _Emit, v: str):
        k, x, acc, o = E.tmp(), E.tmp(), E.tmp(), E.tmp()
        ls, e = value.emit(E, x)  # type: ignore[union-attr]
        return [f"if {v}.__class__ is not dict: {E.FAIL}", f"{acc} = []", f"for {k}, {x} in {v}.items():",
                f"    if {k}.__class__ is not str: {E.FAIL}", *_indent(ls),
                f"    {acc}.append({_fstring([(True, f'_astr({k})'), (False, ':'), (True, e)])})",
                f"{o} = '{{' + ','.join({acc}) + '}}'"], o

    def emit_any(E: _Emit, v: str):
        # Free-form JSON: the checked conversion (string keys), then json's own encoder for the text.
        o, f = E.tmp(), E.const(enc)
        return [f"if {v}.__class__ is not dict: {E.FAIL}", "try:", f"    {o} = ''.join(_CENC({f}({v}), 0))",
                f"except (_Bad, TypeError, ValueError): {E.FAIL}"], o

    if value is None:
        emit = emit_any
    else:
        emit = emit_typed if value.emit is not None else None
    return Codec(enc, dec, schema, emit=_with_null(emit, nullable))


def _nested(cls: type, nullable: bool) -> Codec:
    nf = len(cls._fields)  # type: ignore[attr-defined]

    def enc(v: Any) -> Optional[dict]:
        if isinstance(v, cls):
            return v._enc_fields()  # type: ignore[attr-defined]
        if v is None:
            if nullable:
                return None
            raise _Bad(f"expected {cls.__name__}, got None")
        if isinstance(v, dict):
            return cls._dec_fields(v)._enc_fields()  # type: ignore[attr-defined]
        if isinstance(v, (tuple, list)) and len(v) == nf:
            return cls(*v)._enc_fields()
        raise _Bad(f"expected {cls.__name__} (or a {nf}-tuple), got {type(v).__name__}")

    def dec(v: Any) -> Any:
        if v.__class__ is dict:
            return cls._dec_fields(v)  # type: ignore[attr-defined]
        if v is None and nullable:
            return None
        raise _Bad(f"expected object, got {_jtype(v)}")

    sub = dict(cls.json_schema_fragment())  # type: ignore[attr-defined]
    if nullable:
        sub = {"anyOf": [sub, {"type": "null"}]}
    return Codec(enc, dec, sub, emit=_with_null(_struct_emitter(cls), nullable))


def _struct_emitter(cls: type):
    """Inline emitter for a nested record (exact class only), or None if it has no plain fast form."""
    codecs = cls._codecs  # type: ignore[attr-defined]
    if getattr(cls, "_check_encoded", None) or any(c.emit is None or meta.get("omit_default")
                                                     for _, c, meta in codecs):
        return None

    def emit(E: _Emit, v: str):
        lines = [f"if {v}.__class__ is not {E.const(cls)}: {E.FAIL}"]
        parts: list[tuple[bool, str]] = [(False, "{")]
        for j, (name, c, _) in enumerate(codecs):
            x = E.tmp()
            ls, e = c.emit(E, x)
            lines += [f"{x} = {v}.{name}", *ls]
            parts += [(False, ("," if j else "") + _ascii_str(name) + ":"), (True, e)]
        o = E.tmp()
        lines.append(f"{o} = {_fstring(parts + [(False, '}')])}")
        return lines, o

    return emit


def _unwrap_optional(hint: Any) -> tuple[Any, bool]:
    origin = typing.get_origin(hint)
    if origin is Union or origin is types.UnionType:
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        nullable = len(args) != len(typing.get_args(hint))
        if len(args) != 1:
            raise TypeError(f"unsupported union {hint!r}")
        return args[0], nullable
    return hint, False


def _compile(hint: Any, meta: dict) -> Codec:
    inner, nullable = _unwrap_optional(hint)
    origin = typing.get_origin(inner)
    if inner is float:
        return _number(nullable, meta.get("min"), meta.get("max"), bool(meta.get("memo")))
    if inner is int:
        return _integer(nullable, meta.get("min"), meta.get("max"))
    if inner is bool:
        return _boolean(nullable)
    if inner is str:
        return _string(nullable, None)
    if origin is Literal:
        choices = typing.get_args(inner)
        if not all(isinstance(c, str) for c in choices):
            raise TypeError(f"only string Literals are supported: {inner!r}")
        return _string(nullable, tuple(choices))
    if origin is list:
        (item_hint,) = typing.get_args(inner)
        item = _compile(item_hint, {"min": meta.get("item_min"), "max": meta.get("item_max"), "memo": meta.get("memo")})
        return _array(item, nullable, meta.get("length"))
    if origin is dict:
        khint, vhint = typing.get_args(inner)
        if khint is not str:
            raise TypeError("only dict[str, ...] is supported")
        if vhint is Any:
            return _mapping(None, nullable)
        return _mapping(_compile(vhint, {"min": meta.get("item_min"), "max": meta.get("item_max")}), nullable)
    if isinstance(inner, type) and issubclass(inner, _Struct):
        return _nested(inner, nullable)
    raise TypeError(f"unsupported field type {hint!r}")


# --- struct machinery -----------------------------------------------------

class _Struct:
    """Base of every message and nested record; methods generated by _compiled."""

    __slots__ = ()
    _fields: ClassVar[tuple[str, ...]]
    _codecs: ClassVar[tuple]  # (name, Codec, metadata) per field
    _schema_fragment: ClassVar[dict]

    def _enc_fields(self) -> dict:  # replaced per class
        raise NotImplementedError

    @classmethod
    def _dec_fields(cls, d: dict):  # replaced per class
        raise NotImplementedError

    @classmethod
    def json_schema_fragment(cls) -> dict:
        return cls._schema_fragment


def _compiled(cls):
    """Generate _enc_fields/_dec_fields and the schema fragment from the fields.

    The generated code (like dataclasses' own __init__) inlines each field's
    fast check and only calls the checked slow path for values that are not
    already wire-ready: that keeps a 16-field message in single-digit
    microseconds on a laptop core.
    """
    hints = typing.get_type_hints(cls)
    ns: dict[str, Any] = {"_Bad": _Bad, "_INF": _INF, "cls": cls}
    props: dict[str, Any] = {}
    required: list[str] = []
    enc_body: list[str] = []
    enc_items: list[str] = []
    enc_omit: list[str] = []
    dec_body: list[str] = []
    codecs = []
    for i, f in enumerate(dataclasses.fields(cls)):
        name = f.name
        meta = dict(f.metadata) if f.metadata else {}
        codec = _compile(hints[name], meta)
        codecs.append((name, codec, meta))
        ns.update(codec.consts)
        ns[f"_e{i}"], ns[f"_d{i}"] = codec.enc, codec.dec
        schema = dict(codec.schema)
        desc = meta.get("desc") or ""
        if meta.get("unit"):
            desc = f"{desc} [{meta['unit']}]" if desc else f"[{meta['unit']}]"
        if desc:
            schema["description"] = desc
        props[name] = schema
        has_default = f.default is not dataclasses.MISSING
        has_factory = f.default_factory is not dataclasses.MISSING
        if meta.get("omit_default") and not has_default:
            raise TypeError(f"{cls.__name__}.{name}: omit_default needs a plain default")
        ns[f"_def{i}"] = f.default if has_default else None
        ns[f"_fac{i}"] = f.default_factory if has_factory else None
        enc_check = f"if not {codec.fast.format(v='v')}: v = _e{i}(v)" if codec.fast else f"v = _e{i}(v)"
        dec_check = f"if not {codec.fast.format(v='v')}: v = _d{i}(v)" if codec.fast else f"v = _d{i}(v)"
        # encode
        if meta.get("omit_default"):
            enc_omit += [f"    _p = {name!r}", f"    v = self.{name}", f"    if v != _def{i}:",
                         f"        {enc_check}", f"        d[{name!r}] = v"]
        else:
            enc_body += [f"    _p = {name!r}", f"    v = self.{name}", f"    {enc_check}", f"    o{i} = v"]
            enc_items.append(f"{name!r}: o{i}")
        # decode
        dec_body += [f"    _p = {name!r}", f"    if {name!r} in d:", f"        v = d[{name!r}]",
                     f"        {dec_check}", f"        o{i} = v"]
        if has_default:
            dec_body += ["    else:", f"        o{i} = _def{i}"]
        elif has_factory:
            dec_body += ["    else:", f"        o{i} = _fac{i}()"]
        else:
            dec_body += ["    else:", "        raise _Bad('missing required field', '')"]
            required.append(name)
    n = len(dataclasses.fields(cls))
    ns["_chk_enc"] = getattr(cls, "_check_encoded", None)
    ns["_chk_dec"] = getattr(cls, "_check_decoded", None)
    src = ["def _enc_fields(self):", "    _p = ''", "    try:", *["    " + s for s in enc_body],
           "        d = {" + ", ".join(enc_items) + "}", *["    " + s for s in enc_omit],
           *(["        _p = ''", "        _chk_enc(d)"] if ns["_chk_enc"] else []),
           "    except _Bad as e:", "        raise _Bad(e.reason, ('.' + _p if _p else '') + e.path) from None",
           "    return d",
           "def _dec_fields(cls, d):", "    _p = ''", "    try:", *["    " + s for s in dec_body],
           "        m = cls(" + ", ".join(f"o{i}" for i in range(n)) + ")",
           *(["        _p = ''", "        _chk_dec(m)"] if ns["_chk_dec"] else []),
           "    except _Bad as e:", "        raise _Bad(e.reason, ('.' + _p if _p else '') + e.path) from None",
           "    return m"]
    exec("\n".join(src), ns)
    cls._enc_fields = ns["_enc_fields"]
    cls._dec_fields = classmethod(ns["_dec_fields"])
    cls._fields = tuple(f.name for f in dataclasses.fields(cls))
    cls._codecs = tuple(codecs)
    cls._schema_fragment = {"type": "object", "properties": props, "required": required}
    return cls


def _struct(cls):
    return _compiled(dataclass(slots=True)(cls))


_ENCODER = json.JSONEncoder(ensure_ascii=True, allow_nan=False, separators=(",", ":"), check_circular=False)
try:
    # _ENCODER.encode(d) builds this C encoder afresh on every call (json.encoder.iterencode);
    # one instance with the same settings gives the same text without that cost.
    from json.encoder import c_make_encoder as _c_make_encoder  # _ascii_str: imported above

    _C_ENCODER = _c_make_encoder(None, _ENCODER.default, _ascii_str, None, ":", ",", False, False, False)
except (ImportError, TypeError):  # pragma: no cover - a Python without the C accelerator
    _C_ENCODER = None


def _dumps_ascii(d: dict) -> bytes:
    """_ENCODER.encode(d).encode("ascii") for a dict (same text, same TypeError/ValueError)."""
    if _C_ENCODER is None:  # pragma: no cover
        return _ENCODER.encode(d).encode("ascii")
    return "".join(_C_ENCODER(d, 0)).encode("ascii")


def _reject_constant(name: str):
    raise ValueError(f"non-finite constant {name} is not allowed")


_DECODER = json.JSONDecoder(parse_constant=_reject_constant)


class Message(_Struct):
    """A top-level message: has a schema name, maybe a telemetry stream."""

    __slots__ = ()
    schema_name: ClassVar[str]
    stream: ClassVar[Optional[str]]  # telemetry stream name, if it is one

    def to_dict(self) -> dict:
        """The JSON-native dict exactly as it goes on the wire (validated)."""
        try:
            return self._enc_fields()
        except _Bad as e:
            raise MessageError(f"{self.schema_name}{e.path}: {e.reason}") from None

    def encode(self) -> bytes:
        """The compact JSON bytes of this message (MessageError if a field is invalid).

        Replaced per class by a generated text encoder (_fast_encoders) that
        gives exactly these bytes; this checked form is its fallback.
        """
        return self._encode_checked()

    def _encode_checked(self) -> bytes:
        """The reference encoding: validated wire dict -> json's C encoder."""
        d = self.to_dict()
        try:
            return _dumps_ascii(d)
        except (TypeError, ValueError) as e:  # only free-form dicts (Command.args) get here
            raise MessageError(f"{self.schema_name}: cannot encode as JSON: {e}") from None

    @classmethod
    def json_bytes(cls, *args: Any, **fields: Any) -> bytes:
        """cls(*args, **fields).encode(), without building the instance when the values are wire-ready.

        For hot logging paths that only need the bytes (replaced per class
        by a generated function with the class's own signature).
        """
        return cls(*args, **fields).encode()

    @classmethod
    def from_dict(cls, d: Any):
        if d.__class__ is not dict:
            raise MessageError(f"{cls.schema_name}: expected a JSON object, got {_jtype(d)}")
        try:
            return cls._dec_fields(d)
        except _Bad as e:
            raise MessageError(f"{cls.schema_name}{e.path}: {e.reason}") from None

    @classmethod
    def decode(cls, payload: Union[bytes, bytearray, memoryview, str]):
        return cls.from_dict(parse_json(payload, cls.schema_name))

    @classmethod
    def json_schema(cls) -> dict:
        """A fresh copy of this message's JSON Schema (safe to mutate)."""
        return json.loads(json.dumps(cls._full_schema))  # type: ignore[attr-defined]


MESSAGE_TYPES: dict[str, type[Message]] = {}  # schema name -> class
STREAM_TYPES: dict[str, type[Message]] = {}  # telemetry stream -> class


_FAIL_ = object()
_MISSING = object()


def _fast_encoders(cls) -> None:
    """Generate cls.encode and cls.json_bytes (see "fast text encoders" above).

    Both run the same generated checks-and-f-string body over local
    variables; when a value is not wire-ready the body returns _FAIL_ and
    the caller returns the checked path's result (bytes or the same
    MessageError), so the fast form can only be faster, never different.
    """
    codecs = cls._codecs
    if _C_ENCODER is None or any(c.emit is None for _, c, _ in codecs):
        return  # pragma: no cover - every current message type has a fast form
    ns: dict[str, Any] = {"_FAIL_": _FAIL_, "_MISSING": _MISSING, "_Bad": _Bad, "_INF": _INF, "_F64": _NotYet,
                          "_float": float, "_astr": _ascii_str, "_CENC": _C_ENCODER,
                          "_MEMO": _MEMO, "_memo_repr": _memo_repr,
                          "_SIMPLE": frozenset((bool, int, float, str, type(None))),
                          "_chk": getattr(cls, "_check_encoded", None)}
    E = _Emit(ns)
    body: list[str] = []
    parts: list[tuple[bool, str]] = [(False, "{")]
    omitted: list[str] = []
    check_dict: list[str] = []
    first = True
    for i, (name, c, meta) in enumerate(codecs):
        v = f"v{i}"
        ls, e = c.emit(E, v)
        if meta.get("omit_default"):
            # as _enc_fields: left out when equal to the default, appended after the other fields
            ns[f"_def{i}"] = cls.__dataclass_fields__[name].default
            omitted += [f"if {v}.__class__ not in _SIMPLE: {E.FAIL}", f"if {v} != _def{i}:", *_indent(ls),
                        f"    _tail += {_fstring([(False, ',' + _ascii_str(name) + ':'), (True, e)])}"]
            if ns["_chk"]:
                omitted.append(f"    _d[{name!r}] = {v}")
            continue
        body += ls
        parts += [(False, ("" if first else ",") + _ascii_str(name) + ":"), (True, e)]
        check_dict.append(f"{name!r}: {v}")
        first = False
    if omitted:
        body.append("_tail = ''")
        if ns["_chk"]:
            body.append("_d = {" + ", ".join(check_dict) + "}")
        body += omitted
        parts.append((True, "_tail"))
    elif ns["_chk"]:
        body.append("_d = {" + ", ".join(check_dict) + "}")
    if ns["_chk"]:
        body += ["try:", "    _chk(_d)", f"except _Bad: {E.FAIL}"]
    body.append(f"return {_fstring(parts + [(False, '}')])}.encode()")
    names = [n for n, _, _ in codecs]
    fields = cls.__dataclass_fields__
    sig = []
    for i, n in enumerate(names):
        f = fields[n]
        if f.default is not dataclasses.MISSING:
            ns[f"_sd{i}"] = f.default
            sig.append(f"{n}=_sd{i}")
        elif f.default_factory is not dataclasses.MISSING:
            sig.append(f"{n}=_MISSING")
        else:
            sig.append(n)
    src = ["def _text(" + ", ".join(f"v{i}" for i in range(len(names))) + "):", *_indent(body),
           "def encode(self):",
           "    t = _text(" + ", ".join(f"self.{n}" for n in names) + ")",
           "    return _checked(self) if t is _FAIL_ else t",
           "def json_bytes(" + ", ".join(sig) + "):"]
    for i, n in enumerate(names):
        if fields[n].default_factory is not dataclasses.MISSING:
            ns[f"_fac{i}"] = fields[n].default_factory
            src.append(f"    if {n} is _MISSING: {n} = _fac{i}()")
    src += ["    t = _text(" + ", ".join(names) + ")",
            "    return _cls(" + ", ".join(names) + ").encode() if t is _FAIL_ else t"]
    ns["_checked"] = Message._encode_checked
    ns["_cls"] = cls
    code = "\n".join(src).replace(E.FAIL, "return _FAIL_")
    exec(code, ns)
    _FAST_NS.append(ns)
    cls.encode = ns["encode"]
    cls._fast_text = staticmethod(ns["_text"])  # field values -> bytes or _FAIL_ (tests look at which)
    cls._fast_source = code
    if "__post_init__" not in cls.__dict__:  # a __post_init__ may change values: build the instance
        cls.json_bytes = staticmethod(ns["json_bytes"])


def _message(schema_name: str, stream: Optional[str] = None):
    def wrap(cls):
        cls = _struct(cls)
        _fast_encoders(cls)
        cls.schema_name = schema_name
        cls.stream = stream
        doc = (cls.__doc__ or "").strip().split("\n\n")[0].replace("\n", " ")
        cls._full_schema = {
            "$schema": JSON_SCHEMA_DIALECT,
            "title": schema_name,
            "description": doc,
            **cls._schema_fragment,
        }
        MESSAGE_TYPES[schema_name] = cls
        if stream is not None:
            STREAM_TYPES[stream] = cls
        return cls

    return wrap


def parse_json(payload: Any, what: str = "message") -> Any:
    """bytes -> JSON value with one-line MessageErrors for every kind of garbage."""
    if isinstance(payload, str):
        text = payload
    elif isinstance(payload, (bytes, bytearray, memoryview)):
        try:
            text = str(payload, "utf-8")
        except UnicodeDecodeError as e:
            raise MessageError(f"{what}: payload is not valid UTF-8 (byte {e.start}: {e.reason})") from None
    else:
        raise MessageError(f"{what}: payload must be bytes or str, got {type(payload).__name__}")
    try:
        return _DECODER.decode(text)
    except json.JSONDecodeError as e:
        raise MessageError(f"{what}: not JSON ({e.msg} at line {e.lineno} col {e.colno})") from None
    except (ValueError, RecursionError) as e:
        raise MessageError(f"{what}: not acceptable JSON ({e})") from None


# --- enums ----------------------------------------------------------------

Phase = Literal["idle", "accelerate", "pulse", "hold", "stop", "sysid"]
Level = Literal["info", "warn", "error"]
Direction = Literal["rx", "tx"]
Verb = Literal["arm", "disarm", "circle", "figure-eight", "sysid", "stop", "estop", "reset", "set-params", "heartbeat"]

PHASES: tuple[str, ...] = typing.get_args(Phase)
LEVELS: tuple[str, ...] = typing.get_args(Level)
VERBS: tuple[str, ...] = typing.get_args(Verb)
assert VERBS == keys.VERBS, "protocol.keys.VERBS and messages.Verb disagree"

_T_NS = "sender monotonic clock"
_SEQ = "sender sequence number for this stream"


# --- messages -------------------------------------------------------------

@_struct
class Ref(_Struct):
    """Active controller reference (the next hold's while pulsing)."""

    u: float = fld("reference longitudinal speed", unit="m/s", memo=True)
    beta: float = fld("reference sideslip angle", unit="rad", memo=True)
    r: float = fld("reference yaw rate, >0 counter-clockwise", unit="rad/s", memo=True)


@_message("drift.State", "state")
class State(Message):
    """Controller and estimator state, one per control period.

    Estimator and pose fields are null until the estimator / dead reckoning
    has produced a value; u and r are null before the first wheel-speed /
    IMU frames arrived.
    """

    t_ns: int = fld(_T_NS, unit="ns", min=0, max=INT64_MAX)
    seq: int = fld(_SEQ, min=0, max=INT64_MAX)
    phase: Phase = fld("controller phase")
    ref: Ref = fld("controller reference")
    u: Optional[float] = fld("measured longitudinal speed (wheel odometry)", unit="m/s")
    r: Optional[float] = fld("measured yaw rate (gyro, bias-corrected)", unit="rad/s")
    beta_est: Optional[float] = fld("estimated sideslip angle", unit="rad")
    beta_std: Optional[float] = fld("estimator 1-sigma of beta", unit="rad", min=0.0)
    beta_int: Optional[float] = fld("integrator (baseline) sideslip estimate", unit="rad")
    u_est: Optional[float] = fld("estimated longitudinal speed", unit="m/s")
    v_est: Optional[float] = fld("estimated lateral speed", unit="m/s")
    r_est: Optional[float] = fld("estimated yaw rate", unit="rad/s")
    X: Optional[float] = fld("dead-reckoned world x", unit="m")
    Y: Optional[float] = fld("dead-reckoned world y", unit="m")
    psi: Optional[float] = fld("dead-reckoned heading", unit="rad")
    safety_state: str = fld("safety supervisor state")


@_message("drift.TorqueCmd", "torque_cmd")
class TorqueCmd(Message):
    """Wheel torques commanded this control period, FL, FR, RL, RR."""

    t_ns: int = fld(_T_NS, unit="ns", min=0, max=INT64_MAX)
    seq: int = fld(_SEQ, min=0, max=INT64_MAX)
    tau: list[float] = fld("commanded wheel torque FL, FR, RL, RR", unit="N m", length=4, memo=True)


@_message("drift.Feedback", "feedback")
class Feedback(Message):
    """Latest motor-controller feedback per wheel, FL, FR, RL, RR."""

    t_ns: int = fld(_T_NS, unit="ns", min=0, max=INT64_MAX)
    seq: int = fld(_SEQ, min=0, max=INT64_MAX)
    tau_meas: list[float] = fld("measured wheel torque", unit="N m", length=4)
    wheel_speed: list[float] = fld("wheel angular speed", unit="rad/s", length=4)
    axis_state: list[int] = fld("ODrive axis state", length=4, item_min=0, item_max=255)
    axis_error: list[int] = fld("ODrive axis error bitmask", length=4, item_min=0, item_max=UINT32_MAX)


@_message("drift.Safety", "safety")
class Safety(Message):
    """Safety supervisor state; published on change and periodically."""

    t_ns: int = fld(_T_NS, unit="ns", min=0, max=INT64_MAX)
    seq: int = fld(_SEQ, min=0, max=INT64_MAX)
    state: str = fld("supervisor state")
    reason: str = fld("why the supervisor is in this state")
    event: Optional[str] = fld("the event that caused the last transition, if any")


@_message("drift.CanStats", "can_stats")
class CanStats(Message):
    """CAN interface counters since start, bus load and per-node silence.

    age_ms is indexed by node in the CAN layer's order (by default the
    motor controllers FL, FR, RL, RR, then the IMU node); null = never heard.
    bus_load is a fraction of the bus bit rate (estimates may exceed 1).
    """

    t_ns: int = fld(_T_NS, unit="ns", min=0, max=INT64_MAX)
    seq: int = fld(_SEQ, min=0, max=INT64_MAX)
    rx_frames: int = fld("frames received", min=0)
    tx_frames: int = fld("frames sent", min=0)
    rx_errors: dict[str, int] = fld("receive-side errors by kind", item_min=0)
    error_frames: int = fld("CAN error frames seen", min=0)
    bus_load: float = fld("bus load, fraction of bit rate", min=0.0)
    age_ms: list[Optional[float]] = fld("time since last frame from each node", unit="ms", item_min=0.0)
    tx_errors: int = fld("sends the kernel refused (ENOBUFS, ENETDOWN, ...)", min=0, default=0, omit_default=True)
    rx_dropped: Optional[int] = fld("frames the kernel dropped before the agent read them (SO_RXQ_OVFL); "
                                    "null where not readable", min=0, default=None, omit_default=True)


@_message("drift.Event", "event")
class Event(Message):
    """A human-readable event line (also mirrored as foxglove.Log)."""

    t_ns: int = fld(_T_NS, unit="ns", min=0, max=INT64_MAX)
    seq: int = fld(_SEQ, min=0, max=INT64_MAX)
    level: Level = fld("severity")
    source: str = fld("emitting module, e.g. 'safety', 'controller'")
    text: str = fld("message text")


@_message("drift.CommandReply", "cmd_reply")
class CommandReply(Message):
    """The agent's answer to a Command (never sent for heartbeats).

    req_seq / req_sender identify the request answered, so several ground
    stations can tell their replies apart.
    """

    t_ns: int = fld(_T_NS, unit="ns", min=0, max=INT64_MAX)
    seq: int = fld(_SEQ, min=0, max=INT64_MAX)
    verb: Verb = fld("verb of the request")
    accepted: bool = fld("whether the command was accepted")
    reason: str = fld("why (rejection reason, or a short confirmation)")
    req_seq: Optional[int] = fld("seq of the request answered", min=0, max=INT64_MAX, default=None, omit_default=True)
    req_sender: Optional[str] = fld("sender of the request answered", default=None, omit_default=True)


@_message("drift.Command")
class Command(Message):
    """A ground-station request on drift/<vid>/cmd/<verb> (verb repeated in the body)."""

    t_ns: int = fld(_T_NS, unit="ns", min=0, max=INT64_MAX)
    seq: int = fld(_SEQ, min=0, max=INT64_MAX)
    verb: Verb = fld("what to do")
    args: dict[str, Any] = fld("verb-specific arguments (free-form JSON object)", default_factory=dict)
    sender: str = fld("sender identity, e.g. 'ground-station.laptop1'", default="")


@_message("drift.HilTruth")
class HilTruth(Message):
    """HIL plant ground truth (on hil/<vid>/truth; never exists on the car)."""

    t_ns: int = fld(_T_NS, unit="ns", min=0, max=INT64_MAX)
    seq: int = fld(_SEQ, min=0, max=INT64_MAX)
    X: float = fld("world x", unit="m", memo=True)  # the pose repeats X and Y
    Y: float = fld("world y", unit="m", memo=True)
    psi: float = fld("heading", unit="rad")
    u: float = fld("body longitudinal speed", unit="m/s")
    v: float = fld("body lateral speed, >0 left", unit="m/s")
    r: float = fld("yaw rate, >0 counter-clockwise", unit="rad/s")
    beta: float = fld("sideslip atan2(v, u)", unit="rad")
    tau: list[float] = fld("actual wheel torque FL, FR, RL, RR", unit="N m", length=4)
    tau_cmd: list[float] = fld("commanded wheel torque FL, FR, RL, RR", unit="N m", length=4, memo=True)


_HEX = frozenset("0123456789abcdefABCDEF")


@_message("drift.CanFrame")
class CanFrame(Message):
    """One raw CAN frame as seen on the bus (on can/<vid>/frames).

    data is lowercase hex, two digits per byte, exactly dlc bytes (empty for
    remote frames). ext / rtr / err are omitted when false.
    """

    t_ns: int = fld(_T_NS, unit="ns", min=0, max=INT64_MAX)
    seq: int = fld(_SEQ, min=0, max=INT64_MAX)
    id: int = fld("arbitration id (11-bit, or 29-bit when ext)", min=0, max=0x1FFFFFFF)
    dlc: int = fld("data length code", min=0, max=8)
    data: str = fld("payload bytes as hex")
    dir: Direction = fld("rx: received by the logger's interface, tx: sent by it")
    ext: bool = fld("29-bit extended id", default=False, omit_default=True)
    rtr: bool = fld("remote transmission request", default=False, omit_default=True)
    err: bool = fld("error frame", default=False, omit_default=True)

    def __post_init__(self):
        # Coerce bytes payloads to the wire form early so equality after a
        # round trip holds.
        if isinstance(self.data, (bytes, bytearray, memoryview)):
            self.data = bytes(self.data).hex()

    @staticmethod
    def _check_encoded(d: dict) -> None:
        _check_frame(d)

    @staticmethod
    def _check_decoded(m: "CanFrame") -> None:
        _check_frame({"id": m.id, "dlc": m.dlc, "data": m.data, "ext": m.ext, "rtr": m.rtr, "err": m.err})
        m.data = m.data.lower()

    @property
    def payload(self) -> bytes:
        return bytes.fromhex(self.data)


def _check_frame(d: dict) -> None:
    data = d["data"]
    if len(data) % 2 or not _HEX.issuperset(data):
        raise _Bad("must be an even-length hex string", ".data")
    if d.get("rtr"):
        if data:
            raise _Bad("remote frames carry no data", ".data")
    elif len(data) != 2 * d["dlc"]:
        raise _Bad(f"{len(data) // 2} bytes but dlc={d['dlc']}", ".data")
    if not d.get("ext") and d["id"] > 0x7FF and not d.get("err"):
        raise _Bad(f"{d['id']:#x} does not fit 11 bits (set ext for 29-bit ids)", ".id")


# Make the extra CanFrame checks part of the compiled schema text too.
CanFrame._full_schema["properties"]["data"]["pattern"] = "^([0-9a-fA-F]{2}){0,8}$"  # type: ignore[attr-defined]


def example_messages() -> dict[str, Message]:
    """One plausible instance of every message type, keyed by schema name.

    For tests, benchmarks and documentation of the wire format.
    """
    t = 123_456_789_012
    out = [
        State(t_ns=t, seq=41_000, phase="hold", ref=Ref(2.1, -0.42, 2.3), u=2.0813, r=2.2917, beta_est=-0.4123,
              beta_std=0.0311, beta_int=-0.398, u_est=2.0711, v_est=-0.9012, r_est=2.2871, X=3.1419, Y=-1.2345,
              psi=12.3456, safety_state="armed"),
        TorqueCmd(t_ns=t, seq=41_000, tau=[0.1234, 0.4567, -0.2345, 0.7123]),
        Feedback(t_ns=t, seq=41_000, tau_meas=[0.12, 0.45, -0.23, 0.71], wheel_speed=[41.2, 55.3, 39.9, 60.1],
                 axis_state=[8, 8, 8, 8], axis_error=[0, 0, 0, 0]),
        Safety(t_ns=t, seq=41_000, state="armed", reason="heartbeat ok", event=None),
        CanStats(t_ns=t, seq=41_000, rx_frames=1_234_567, tx_frames=654_321, rx_errors={"overrun": 0, "crc": 2},
                 error_frames=1, bus_load=0.31, age_ms=[1.2, 0.8, 1.9, 2.2, 0.4]),
        Event(t_ns=t, seq=41_000, level="info", source="controller", text="hold -> pulse"),
        CommandReply(t_ns=t, seq=12, verb="circle", accepted=True, reason="started", req_seq=3,
                     req_sender="ground-station.laptop1"),
        Command(t_ns=t, seq=3, verb="circle", args={"u": 2.1, "r": 2.3}, sender="ground-station.laptop1"),
        HilTruth(t_ns=t, seq=41_000, X=3.14, Y=-1.23, psi=12.34, u=2.08, v=-0.9, r=2.29, beta=-0.41,
                 tau=[0.12, 0.45, -0.23, 0.71], tau_cmd=[0.1234, 0.4567, -0.2345, 0.7123]),
        CanFrame(t_ns=t, seq=41_000, id=0x00E, dlc=4, data="cdcc4c3e", dir="tx"),
    ]
    return {type(x).schema_name: x for x in out}


# --- lookup and module-level API -----------------------------------------

TYPE_ALIASES: dict[str, type[Message]] = {}
for _cls in MESSAGE_TYPES.values():
    TYPE_ALIASES[_cls.schema_name] = _cls
    TYPE_ALIASES[_cls.__name__] = _cls
    if _cls.stream:
        TYPE_ALIASES[_cls.stream] = _cls
TYPE_ALIASES["truth"] = HilTruth
TYPE_ALIASES["frames"] = CanFrame
TYPE_ALIASES["command"] = Command

_KEY_CACHE: dict[str, type[Message]] = {}


def message_type(stream_or_type: Union[str, type]) -> type[Message]:
    """Resolve a stream name, class name, schema name or concrete key to a class.

    Accepted: "state", "State", "drift.State", "truth", "frames", "command",
    or a key such as "drift/car1/telemetry/state", "drift/car1/cmd/arm",
    "hil/car1/truth", "can/car1/frames".
    """
    if isinstance(stream_or_type, type) and issubclass(stream_or_type, Message):
        return stream_or_type
    if not isinstance(stream_or_type, str):
        raise MessageError(f"message type must be a str or a Message class, got {type(stream_or_type).__name__}")
    cls = TYPE_ALIASES.get(stream_or_type) or _KEY_CACHE.get(stream_or_type)  # type: ignore[arg-type]
    if cls is not None:
        return cls
    if isinstance(stream_or_type, str) and "/" in stream_or_type:
        try:
            pk = keys.parse_key(stream_or_type)
        except keys.KeyExprError as e:
            raise MessageError(str(e)) from None
        cls = {"telemetry": None, "cmd": Command, "truth": HilTruth, "can": CanFrame}.get(pk.kind)
        if pk.kind == "telemetry":
            cls = STREAM_TYPES.get(pk.name)
        if cls is not None:
            if len(_KEY_CACHE) < 4096:
                _KEY_CACHE[stream_or_type] = cls
            return cls
    raise MessageError(f"unknown message type or stream {stream_or_type!r}")


def encode(msg: Message) -> bytes:
    if not isinstance(msg, Message):
        raise MessageError(f"not a message: {type(msg).__name__}")
    return msg.encode()


def decode(stream_or_type: Union[str, type], payload: Union[bytes, bytearray, memoryview, str]) -> Message:
    """Parse and validate payload as the given type; MessageError on any garbage."""
    return message_type(stream_or_type).decode(payload)


def json_schema(stream_or_type: Union[str, type]) -> dict:
    """The JSON Schema for a drift message or a Foxglove well-known schema name."""
    if isinstance(stream_or_type, str) and stream_or_type in FOXGLOVE_SCHEMAS:
        return json.loads(json.dumps(FOXGLOVE_SCHEMAS[stream_or_type]))
    return message_type(stream_or_type).json_schema()


def schema_name(stream_or_type: Union[str, type]) -> str:
    return message_type(stream_or_type).schema_name


# --- Foxglove well-known schemas -----------------------------------------
# Field layout copied from foxglove/schemas, schemas/jsonschema/*.json
# (commit dd8b4f38df88908e05f3ddee18ffddfa5ef7a4cd, 2025-02-19).

def _fg_time(desc: str) -> dict:
    return {
        "type": "object",
        "title": "time",
        "properties": {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
        },
        "description": desc,
    }


def _fg_vector3(desc: str) -> dict:
    return {
        "title": "foxglove.Vector3",
        "description": desc,
        "type": "object",
        "properties": {
            "x": {"type": "number", "description": "x coordinate length"},
            "y": {"type": "number", "description": "y coordinate length"},
            "z": {"type": "number", "description": "z coordinate length"},
        },
    }


def _fg_quaternion(desc: str) -> dict:
    return {
        "title": "foxglove.Quaternion",
        "description": desc,
        "type": "object",
        "properties": {
            "x": {"type": "number", "description": "x value"},
            "y": {"type": "number", "description": "y value"},
            "z": {"type": "number", "description": "z value"},
            "w": {"type": "number", "description": "w value"},
        },
    }


_FG_COMMENT = "Generated by https://github.com/foxglove/foxglove-sdk"

FOXGLOVE_POSE_IN_FRAME: dict = {
    "title": "foxglove.PoseInFrame",
    "description": "A timestamped pose for an object or reference frame in 3D space",
    "$comment": _FG_COMMENT,
    "type": "object",
    "properties": {
        "timestamp": _fg_time("Timestamp of pose"),
        "frame_id": {"type": "string", "description": "Frame of reference for pose position and orientation"},
        "pose": {
            "title": "foxglove.Pose",
            "description": "Pose in 3D space",
            "type": "object",
            "properties": {
                "position": _fg_vector3("Point denoting position in 3D space"),
                "orientation": _fg_quaternion("Quaternion denoting orientation in 3D space"),
            },
        },
    },
}

FOXGLOVE_FRAME_TRANSFORM: dict = {
    "title": "foxglove.FrameTransform",
    "description": "A transform between two reference frames in 3D space",
    "$comment": _FG_COMMENT,
    "type": "object",
    "properties": {
        "timestamp": _fg_time("Timestamp of transform"),
        "parent_frame_id": {"type": "string", "description": "Name of the parent frame"},
        "child_frame_id": {"type": "string", "description": "Name of the child frame"},
        "translation": _fg_vector3("Translation component of the transform"),
        "rotation": _fg_quaternion("Rotation component of the transform"),
    },
}

FOXGLOVE_LOG_LEVELS: dict[str, int] = {"UNKNOWN": 0, "DEBUG": 1, "INFO": 2, "WARNING": 3, "ERROR": 4, "FATAL": 5}

FOXGLOVE_LOG: dict = {
    "title": "foxglove.Log",
    "description": "A log message",
    "$comment": _FG_COMMENT,
    "type": "object",
    "properties": {
        "timestamp": _fg_time("Timestamp of log message"),
        "level": {
            "title": "foxglove.LogLevel",
            "description": "Log level",
            "oneOf": [{"title": k, "const": v} for k, v in FOXGLOVE_LOG_LEVELS.items()],
        },
        "message": {"type": "string", "description": "Log message"},
        "name": {"type": "string", "description": "Process or node name"},
        "file": {"type": "string", "description": "Filename"},
        "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
    },
}

FOXGLOVE_SCHEMAS: dict[str, dict] = {
    "foxglove.PoseInFrame": FOXGLOVE_POSE_IN_FRAME,
    "foxglove.FrameTransform": FOXGLOVE_FRAME_TRANSFORM,
    "foxglove.Log": FOXGLOVE_LOG,
}

# our event levels -> Foxglove LogLevel
EVENT_TO_FOXGLOVE_LEVEL: dict[str, int] = {"info": 2, "warn": 3, "error": 4}


def foxglove_time(t_ns: int) -> dict:
    """ns -> Foxglove {sec, nsec} (t_ns must be a non-negative integer)."""
    t = operator.index(t_ns)
    if t < 0:
        raise MessageError(f"foxglove time: t_ns must be >= 0, got {t}")
    sec, nsec = divmod(t, 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _finite(name: str, x: Any) -> float:
    try:
        f = float(x)
    except (TypeError, ValueError):
        raise MessageError(f"{name}: expected a number, got {type(x).__name__}") from None
    if not math.isfinite(f):
        raise MessageError(f"{name}: non-finite {f!r}")
    return f


def yaw_quaternion(psi: float) -> dict:
    """Rotation about +z (z up, the body frame's yaw) as a Foxglove quaternion."""
    h = 0.5 * _finite("psi", psi)
    return {"x": 0.0, "y": 0.0, "z": math.sin(h), "w": math.cos(h)}


def pose_in_frame(t_ns: int, X: float, Y: float, psi: float, frame_id: str = "world") -> dict:
    """foxglove.PoseInFrame of a planar pose (z = 0)."""
    return {
        "timestamp": foxglove_time(t_ns),
        "frame_id": frame_id,
        "pose": {
            "position": {"x": _finite("X", X), "y": _finite("Y", Y), "z": 0.0},
            "orientation": yaw_quaternion(psi),
        },
    }


def pose_in_frame_json(t_ns: int, X: float, Y: float, psi: float, frame_id: str = "world") -> bytes:
    """The bytes _dumps_ascii(pose_in_frame(...)) gives, written directly (the HIL log's per-period pose).

    Same float() conversions and sin/cos as pose_in_frame, float.__repr__
    for the numbers as json does; anything unusual (non-finite, not a
    float, a negative time, a non-str frame id) takes the checked path and
    its MessageError.
    """
    if (t_ns.__class__ is int and t_ns >= 0 and frame_id.__class__ is str
            and isinstance(X, float) and isinstance(Y, float) and isinstance(psi, float)):
        x, y, h = float(X), float(Y), float(psi)
        if -_INF < x < _INF and -_INF < y < _INF and -_INF < h < _INF:
            h *= 0.5
            sec, nsec = divmod(t_ns, 1_000_000_000)
            xs = _MEMO.get(x) or _memo_repr(x)  # usually the HilTruth X/Y just written
            ys = _MEMO.get(y) or _memo_repr(y)
            return (f'{{"timestamp":{{"sec":{sec},"nsec":{nsec}}},"frame_id":{_ascii_str(frame_id)},"pose":'
                    f'{{"position":{{"x":{xs},"y":{ys},"z":0.0}},'
                    f'"orientation":{{"x":0.0,"y":0.0,"z":{math.sin(h)!r},"w":{math.cos(h)!r}}}}}}}').encode()
    return _dumps_ascii(pose_in_frame(t_ns, X, Y, psi, frame_id))


def frame_transform(
    t_ns: int, X: float, Y: float, psi: float,
    parent_frame_id: str = "world", child_frame_id: str = "base_link",
) -> dict:
    """foxglove.FrameTransform placing child (the car) in parent (the world)."""
    return {
        "timestamp": foxglove_time(t_ns),
        "parent_frame_id": parent_frame_id,
        "child_frame_id": child_frame_id,
        "translation": {"x": _finite("X", X), "y": _finite("Y", Y), "z": 0.0},
        "rotation": yaw_quaternion(psi),
    }


def foxglove_log(t_ns: int, level: Union[int, str], message: str, name: str = "", file: str = "", line: int = 0) -> dict:
    """foxglove.Log; level is a Foxglove int 0..5, a Foxglove name, or info|warn|error."""
    if isinstance(level, str):
        lv = EVENT_TO_FOXGLOVE_LEVEL.get(level, FOXGLOVE_LOG_LEVELS.get(level.upper()))
        if lv is None:
            raise MessageError(f"foxglove log: unknown level {level!r}")
    else:
        lv = operator.index(level)
        if not 0 <= lv <= 5:
            raise MessageError(f"foxglove log: level must be 0..5, got {lv}")
    if int(line) < 0:
        raise MessageError(f"foxglove log: line must be >= 0, got {line}")
    return {"timestamp": foxglove_time(t_ns), "level": lv, "message": str(message),
            "name": str(name), "file": str(file), "line": int(line)}


def log_from_event(ev: Event) -> dict:
    """The foxglove.Log mirror of an Event (name = the event's source)."""
    return foxglove_log(ev.t_ns, ev.level, ev.text, name=ev.source)


__all__ = [
    "MessageError", "Message", "Ref", "State", "TorqueCmd", "Feedback", "Safety", "CanStats", "Event",
    "CommandReply", "Command", "HilTruth", "CanFrame", "MESSAGE_TYPES", "STREAM_TYPES", "PHASES", "LEVELS",
    "VERBS", "message_type", "encode", "decode", "json_schema", "schema_name", "parse_json",
    "FOXGLOVE_SCHEMAS", "FOXGLOVE_POSE_IN_FRAME", "FOXGLOVE_FRAME_TRANSFORM", "FOXGLOVE_LOG",
    "FOXGLOVE_LOG_LEVELS", "foxglove_time", "yaw_quaternion", "pose_in_frame", "pose_in_frame_json", "frame_transform",
    "foxglove_log", "log_from_event", "example_messages", "JSON_SCHEMA_DIALECT", "SCHEMA_ENCODING", "MESSAGE_ENCODING",
]


def can_frame_json(t_ns: int, seq: int, arbitration_id: int, data: bytes, direction: str, err: bool = False) -> bytes:
    """The bytes CanFrame(...).encode() gives for a standard data frame, built directly.

    Logging every frame of the bus (~3200/s) through the generic encoder was
    a quarter of a lockstep run; this is the hot path of the HIL run log and
    the agent's black box (tests check the two encodings are identical).
    """
    e = ',"err":true}' if err else "}"
    return (f'{{"t_ns":{t_ns},"seq":{seq},"id":{arbitration_id},"dlc":{len(data)},"data":"{data.hex()}",'
            f'"dir":"{direction}"{e}').encode()

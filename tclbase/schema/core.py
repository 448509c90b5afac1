"""The machinery of the schema layer: decode a document (msgpack frame, TOML file, parsed map)
against its declaration and turn every failure into one :class:`SchemaError` that names the field.

Declarations are ``msgspec.Struct`` classes (``forbid_unknown_fields``: an unknown key is an
error, never silently ignored) whose fields carry their type and their limits in
``Annotated[..., Meta(...)]``: ranges (``ge``/``le``), lengths (``max_length``), patterns. msgspec
decodes msgpack and converts TOML-parsed maps strictly — ``bool`` is not an ``int``, a string is
not a number, a missing required field is an error — in C, without building an intermediate
object for the common case. Cross-field rules that a type cannot say (a Laplace gossip's ``z``
is 1) live in the Struct's ``__post_init__`` and raise through :func:`invalid`, so that they too
carry a reason and a field.

Why msgspec and not a module of our own: the previous hand-written validators (~1,100 lines in
``wire.py``, the command envelope, the fault spec and three TOML readers) each re-implemented the
same checks with different limits and id rules; msgspec states each limit once, in the type, and
decodes a gossip frame faster than the hand-tuned fast path did
(``benchmarks/bench_schema.py``).
"""

from __future__ import annotations

import math
import re
import tomllib
from functools import cache, lru_cache
from pathlib import Path
from typing import Any, TypeVar

import msgpack
import msgspec

from .types import NAME_RULE

T = TypeVar("T")

# the reasons a frame is dropped for (counter names: drop_<reason>); files only ever say "schema"/"range"
REASONS = ("malformed", "schema", "range", "nonfinite", "kind", "version", "size")

_AT = re.compile(r" - at (?P<key>`key` in )?`\$(?P<path>[^`]*)`$")
_TAGGED = re.compile(r"^\[(?P<reason>[a-z]+)\] (?P<msg>.*)$", re.S)
_FIELD = re.compile(r"(?:unknown|missing required) field `(?P<f>[^`]+)`")


class SchemaError(ValueError):
    """A document does not match its declaration.

    ``path`` is the offending field as a dotted path (``"cons.y"``, ``"fleet.n"``, ``"w[3]"``; empty
    for the whole document), ``reason`` one of :data:`REASONS`, ``source`` what was read (a file
    name, a frame kind). ``str(e)`` reads ``"<source>: <path>: <message>"``."""

    def __init__(self, message: str, path: str = "", reason: str = "schema", source: str = "") -> None:
        self.message, self.path, self.reason, self.source = message, path, reason, source
        super().__init__(": ".join(p for p in (source, path, message) if p))


def invalid(reason: str, field: str, message: str) -> ValueError:
    """The error a ``__post_init__`` raises for a cross-field rule (msgspec re-raises it as a
    validation error; :func:`_error` reads the reason and field back out of it)."""
    return ValueError(f"[{reason}] {field}: {message}")


def _dotted(path: str) -> str:
    return path[1:] if path.startswith(".") else path


def lookup(obj: Any, path: str) -> Any:
    """The value at a msgspec path (``.a.b[2]``) of a plain decoded object, or ``None``."""
    for part in re.findall(r"\.([^.\[]+)|\[(\d+)\]", path):
        key, idx = part
        try:
            obj = obj[key] if key else obj[int(idx)]
        except (KeyError, IndexError, TypeError):
            return None
    return obj


@cache
def _type_info(type_: Any) -> Any:
    """msgspec's inspection of a declaration, once (it walks the whole declaration)."""
    return msgspec.inspect.type_info(type_)


@lru_cache(maxsize=4096)   # paths are bounded by the declarations' sizes; the bound is for safety
def _field_cached(type_: Any, path: str) -> tuple[Any, str]:
    return _field(type_, path)


def _unwrap(t: Any) -> tuple[Any, str]:
    """An inspected type without its ``Metadata`` wrapper, and the description the wrapper held."""
    desc = ""
    while isinstance(t, msgspec.inspect.Metadata):
        desc = desc or (t.extra_json_schema or {}).get("description", "")
        t = t.type
    return t, desc


def _describe(type_: Any, path: str) -> str:
    """The description declared for the field at ``path`` of ``type_`` ("" if none)."""
    return _field_cached(type_, path)[1]


def _field(type_: Any, path: str) -> tuple[Any, str]:
    """The inspected type and description of the field at ``path`` of ``type_``."""
    I = msgspec.inspect
    t: Any = _type_info(type_) if type_ is not None else None
    desc = ""
    for key, idx in re.findall(r"\.([^.\[]+)|\[(\d+)\]", path):
        t, _ = _unwrap(t)
        if isinstance(t, I.UnionType):
            subs = [x for x in t.types if not isinstance(x, I.NoneType)]
            t, _ = _unwrap(subs[0]) if len(subs) == 1 else (None, "")
        if isinstance(t, I.StructType) and key:
            t = next((f.type for f in t.fields if f.encode_name == key), None)
        elif isinstance(t, I.DictType) and key:
            t = t.value_type
        elif isinstance(t, (I.ListType, I.VarTupleType)) and idx:
            t = t.item_type
        elif isinstance(t, I.TupleType) and idx and int(idx) < len(t.item_types):
            t = t.item_types[int(idx)]
        else:
            return None, ""
        t, desc = _unwrap(t)
        if isinstance(t, I.UnionType):
            subs = [x for x in t.types if not isinstance(x, I.NoneType)]
            if len(subs) == 1:
                t, desc = _unwrap(subs[0])
    return t, desc


def _error(e: msgspec.MsgspecError, source: str, raw: Any = None, type_: Any = None) -> SchemaError:
    """Translate a msgspec error into a :class:`SchemaError` with the field and the drop reason."""
    if isinstance(e, msgspec.DecodeError) and not isinstance(e, msgspec.ValidationError):
        return SchemaError(str(e), "", "malformed", source)
    msg = str(e)
    m = _AT.search(msg)
    path = m.group("path") if m else ""
    if m and m.group("key"):
        path += " (a key)"
    msg = msg[: m.start()] if m else msg
    t = _TAGGED.match(msg)
    if t:   # a cross-field rule of a __post_init__: "[reason] field: message"
        field, _, text = t.group("msg").partition(": ")
        full = ".".join(p for p in (_dotted(path), field) if p)
        return SchemaError(text, full, t.group("reason"), source)
    f = _FIELD.search(msg)
    if f:
        path = f"{path}.{f.group('f')}"
        msg = "unknown key" if "unknown" in msg else "required key missing"
    last = path.rpartition(".")[2]
    if msg.startswith(("Invalid value", "Invalid enum value")) and last == "k":
        reason = "kind"                       # another kind of frame
    elif msg.startswith("Invalid enum value") and last == "v":
        reason = "version"
    elif msg.startswith("Invalid enum value"):
        reason = "range"
    elif re.match(r"Expected `(int|float)` [<>]=? ", msg):
        reason = "range"
        if raw is not None:                   # a bound failed: NaN and ±inf fail every bound
            v = lookup(_plain(raw), path)
            if isinstance(v, float) and not math.isfinite(v):
                reason = "nonfinite"
    else:
        reason = "schema"
    if "matching regex" in msg and "A-Za-z0-9_" in msg:   # the Name pattern: say it in words
        msg = NAME_RULE
    elif msg.startswith("Invalid enum value") and type_ is not None:
        t, _ = _field_cached(type_, path)
        if isinstance(t, msgspec.inspect.UnionType):
            t = next((x for x in t.types if isinstance(x, msgspec.inspect.LiteralType)), None)
        if isinstance(t, msgspec.inspect.LiteralType):
            msg = f"{msg}: use one of {', '.join(repr(v) for v in t.values)}"
    elif reason in ("range", "nonfinite") and type_ is not None:
        desc = _describe(type_, path)
        msg = f"{msg} ({desc})" if desc else msg
    return SchemaError(msg, _dotted(path), reason, source)


def _plain(raw: Any) -> Any:
    """Only on the error path: the frame as plain objects, to read the failing value back."""
    if isinstance(raw, (bytes, bytearray, memoryview)):
        try:
            return msgpack.unpackb(raw, raw=False, strict_map_key=False, max_str_len=1 << 16,
                                   max_bin_len=1 << 16, max_array_len=1 << 16, max_map_len=1 << 12, max_ext_len=0)
        except Exception:  # noqa: BLE001 - it already failed to decode; nothing more to learn
            return None
    return raw


@cache
def msgpack_decoder(type_: Any) -> msgspec.msgpack.Decoder:
    """One cached decoder per declaration (building one costs far more than decoding a frame)."""
    return msgspec.msgpack.Decoder(type_)


def decode_msgpack(raw: Any, type_: type[T], limit: int, source: str) -> T:
    """Decode and validate one msgpack frame of at most ``limit`` bytes; raises :class:`SchemaError`."""
    if not isinstance(raw, (bytes, bytearray, memoryview)):
        raise SchemaError("payload is not bytes", "", "malformed", source)
    if len(raw) > limit:
        raise SchemaError(f"{len(raw)} > {limit} bytes", "", "size", source)
    try:
        return msgpack_decoder(type_).decode(raw)
    except msgspec.MsgspecError as e:
        raise _error(e, source, raw, type_) from None


def convert(obj: Any, type_: type[T], source: str) -> T:
    """Validate an already-parsed map (TOML, JSON, command-line overrides merged in) strictly."""
    try:
        return msgspec.convert(obj, type_, strict=True)
    except msgspec.MsgspecError as e:
        raise _error(e, source, obj, type_) from None


def read_toml(path: str | Path) -> dict[str, Any]:
    """A TOML file as a map; unreadable or unparsable files raise :class:`SchemaError` naming it."""
    try:
        return tomllib.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise SchemaError(str(e), "", "malformed", str(path)) from None


def load_toml(path: str | Path, type_: type[T]) -> T:
    """Read a TOML file and validate it against ``type_`` (errors name the file and the field)."""
    return convert(read_toml(path), type_, str(path))


def to_python(x: Any) -> Any:
    """numpy scalars as Python numbers, through maps and lists (code builds configs from numpy
    draws; strict conversion accepts only Python's own ``int``/``float``/``bool``)."""
    if isinstance(x, dict):
        return {k: to_python(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_python(v) for v in x]
    if type(x).__module__ == "numpy" and hasattr(x, "item"):
        return x.item()
    return x


def to_plain(obj: Any) -> Any:
    """A decoded Struct as plain maps and lists (what older callers of the decoders received)."""
    return msgspec.to_builtins(obj)


@cache
def attribute_docs(cls: type) -> dict[str, str]:
    """The numpydoc ``Attributes`` section of a class docstring (and of its bases) as
    ``{field: meaning}`` — the other place a declaration may give a field's meaning (pvlib style,
    for long frames), besides ``Meta(description=...)``."""
    out: dict[str, str] = {}
    for c in reversed(cls.__mro__):
        doc = c.__dict__.get("__doc__") or ""
        m = re.search(r"\n(\s*)Attributes\n\s*-+\n(?P<body>.*?)(?:\n\s*\n\s*\S[^\n]*\n\s*-+\n|\Z)", doc, re.S)
        if not m:
            continue
        name, lines = None, []
        for line in m.group("body").splitlines():
            if re.match(r"^\s{0,4}\S", line) and not line.startswith(" " * 8):
                if name:
                    out[name] = " ".join(lines)
                name, lines = line.split(":")[0].strip(), []
            elif name and line.strip():
                lines.append(line.strip().rstrip("."))
        if name:
            out[name] = " ".join(lines)
    return out


def fields_table(type_: Any, prefix: str = "") -> list[tuple[str, str, str, str, str]]:
    """The declaration as documentation rows ``(field, type, limits, default, meaning)``, nested
    tables flattened into dotted names (the meaning is the ``Meta(description=...)`` of the field
    or of its type, else the class docstring's ``Attributes`` entry): the docs' tables are
    generated from, and tested against, this."""
    rows: list[tuple[str, str, str, str, str]] = []
    notes = attribute_docs(type_)
    for f in _type_info(type_).fields:
        name = f"{prefix}{f.encode_name}"
        t, desc = _unwrap(f.type)
        desc = notes.get(f.name) or desc      # a field's own note beats its type's description
        sub = _struct_of(t)
        if sub is not None:
            rows.extend(fields_table(sub.cls, f"{name}."))
            continue
        if isinstance(t, msgspec.inspect.UnionType) and not desc:
            desc = next((d for d in (_unwrap(x)[1] for x in t.types) if d), "")
        if f.default is not msgspec.NODEFAULT:
            default = _show(f.default)
        elif f.default_factory is not msgspec.NODEFAULT:
            default = _show(f.default_factory())
        else:
            default = "required" if f.required else "absent"
        rows.append((name, _type_name(t), _limits(t), default, desc))
    return rows


def _struct_of(t: Any) -> Any:
    t, _ = _unwrap(t)
    if isinstance(t, msgspec.inspect.StructType):
        return t
    if isinstance(t, msgspec.inspect.UnionType):
        subs = [x for x in t.types if isinstance(x, msgspec.inspect.StructType)]
        return subs[0] if len(subs) == 1 and len(t.types) == 1 else None
    return None


def _show(v: Any) -> str:
    if v is msgspec.UNSET:
        return "absent"
    if isinstance(v, msgspec.Struct):
        return "(table)"
    return repr(v)


def _type_name(t: Any) -> str:
    I = msgspec.inspect
    t, _ = _unwrap(t)
    if isinstance(t, I.UnionType):
        return " | ".join(_type_name(x) for x in t.types if x is not None)
    if isinstance(t, I.LiteralType):
        return " | ".join(repr(v) for v in t.values)
    if isinstance(t, (I.ListType, I.VarTupleType)):
        return f"list[{_type_name(t.item_type)}]"
    if isinstance(t, I.TupleType):
        return f"[{', '.join(_type_name(x) for x in t.item_types)}]"
    if isinstance(t, I.DictType):
        return f"map[{_type_name(t.key_type)}, {_type_name(t.value_type)}]"
    if isinstance(t, I.StructType):
        return t.cls.__name__
    return {I.IntType: "int", I.FloatType: "float", I.StrType: "str", I.BoolType: "bool",
            I.NoneType: "none", I.AnyType: "any"}.get(type(t), type(t).__name__.removesuffix("Type").lower())


def _num(v: float) -> str:
    if isinstance(v, int) and v < 0:
        return f"-{_num(-v)}"
    if isinstance(v, int) and v > 1 << 20 and (v & (v - 1) == 0 or (v + 1) & v == 0):
        e = (v + 1).bit_length() - 1 if (v + 1) & v == 0 else v.bit_length() - 1
        return f"2^{e}" if v & (v - 1) == 0 else f"2^{e} - 1"
    return f"{v:g}"


def _limits(t: Any) -> str:
    I = msgspec.inspect
    t, _ = _unwrap(t)
    if isinstance(t, I.UnionType):
        return "; ".join(x for x in (_limits(s) for s in t.types) if x)
    out = []
    for attr, sym in (("ge", "≥"), ("gt", ">"), ("le", "≤"), ("lt", "<")):
        v = getattr(t, attr, None)
        if v is not None:
            out.append(f"{sym} {_num(v)}")
    for attr, sym in (("min_length", "len ≥"), ("max_length", "len ≤")):
        v = getattr(t, attr, None)
        if v is not None:
            out.append(f"{sym} {v}")
    if getattr(t, "pattern", None):
        out.append("name")
    if isinstance(t, (I.ListType, I.VarTupleType)):
        inner = _limits(t.item_type)
        if inner:
            out.append(f"each {inner}")
    if isinstance(t, I.DictType):
        inner = _limits(t.value_type)
        if inner:
            out.append(f"values {inner}")
    return ", ".join(out)

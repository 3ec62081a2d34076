"""One definition per message: the dataclass's annotations drive encoding, validation
and the JSON Schema that the recorder writes into MCAP.

Supported field types: ``int``, ``float``, ``bool``, ``str``, ``Vec3`` (three finite
floats), ``Literal[...]`` of strings, and ``X | None`` of any of these. Floats must be
finite everywhere: NaN or an infinity on the bus is a bug upstream, never data.
Integers are 64-bit signed (what every consumer, MCAP and numpy included, can hold),
and times (``t_*_ns``) are never negative.

A payload is refused before it is parsed when it is larger than the type's
``MAX_PAYLOAD_BYTES`` or holds more arrays and objects than the type has (one object
and one array per vector field): deep nesting would otherwise reach the parser's
recursion limit, and a huge sample would cost its parse before being refused.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import types
import typing
from typing import Any, ClassVar, Literal, Self, get_args, get_origin

from liveris.errors import LiverisError

Vec3 = tuple[float, float, float]

# Wire encoding of every message: one UTF-8 JSON object per sample.
ENCODING_JSON = "application/json"
SCHEMA_ENCODING = "jsonschema"


class SchemaError(LiverisError, ValueError):
    """A message that does not match its schema; the text is one line naming the field."""

    def __init__(self, message_type: str, field: str | None, problem: str) -> None:
        self.message_type = message_type
        self.field = field
        where = f"{message_type}.{field}" if field else message_type
        super().__init__(f"{where}: {problem}")


INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
# The latest time a message may carry: 2**62 ns is the year 2116 on the Unix epoch.
# Half of int64, so that a horizon, an offset or a difference added to any time stays
# an int64 (a state stamped 2**63 - 1 made its prediction overflow).
TIME_MAX_NS = 2**62


def _int_range(name: str) -> tuple[int, int]:
    """Times are nanoseconds since an epoch or a boot: never negative, at most
    TIME_MAX_NS."""
    if name.startswith("t_") and name.endswith("_ns"):
        return (0, TIME_MAX_NS)
    return (INT64_MIN, INT64_MAX)


def _reject_constant(name: str) -> float:
    # json.loads accepts NaN/Infinity by default; our wire format does not.
    raise ValueError(f"non-finite number {name} is not allowed")


def _unwrap_optional(tp: Any) -> tuple[Any, bool]:
    if get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(get_args(tp)) == 2:
            return args[0], True
        raise TypeError(f"unsupported union {tp}")
    return tp, False


def _compile(msg_type: str, name: str, tp: Any) -> Any:
    """A checker for one field, built once per message type: introspecting the type on
    every message cost more than the rest of decoding."""
    base, optional = _unwrap_optional(tp)
    if base is float:

        def check_float(value: Any) -> Any:
            if type(value) is float and value - value == 0.0:  # finite: inf-inf and nan are nan
                return value
            if value is None and optional:
                return None
            return _check_value(msg_type, name, tp, value)

        return check_float
    if get_origin(base) is tuple:
        n = len(get_args(base))

        def check_vec(value: Any) -> Any:
            if (
                type(value) in (list, tuple)
                and len(value) == n
                and all(type(v) is float and v - v == 0.0 for v in value)
            ):
                return tuple(value)
            if value is None and optional:
                return None
            return _check_value(msg_type, name, tp, value)

        return check_vec
    if base is int:  # exact type: True is not an int here
        lo, hi = _int_range(name)

        def check_int(value: Any) -> Any:
            if type(value) is int and lo <= value <= hi:
                return value
            if value is None and optional:
                return None
            return _check_value(msg_type, name, tp, value)

        return check_int
    if base in (str, bool):  # exact type: 1 is not a bool here

        def check_exact(value: Any) -> Any:
            if type(value) is base:
                return value
            if value is None and optional:
                return None
            return _check_value(msg_type, name, tp, value)

        return check_exact
    if get_origin(base) is Literal:
        allowed = frozenset(get_args(base))

        def check_enum(value: Any) -> Any:
            if (type(value) is str and value in allowed) or (value is None and optional):
                return value
            return _check_value(msg_type, name, tp, value)

        return check_enum
    return lambda value: _check_value(msg_type, name, tp, value)


def _check_value(msg_type: str, name: str, tp: Any, value: Any) -> Any:
    """Return the value converted to its canonical Python type, or raise SchemaError."""
    base, optional = _unwrap_optional(tp)
    if value is None:
        if optional:
            return None
        raise SchemaError(msg_type, name, "is required, got null")
    if base is bool:
        if not isinstance(value, bool):
            raise SchemaError(msg_type, name, f"expected true/false, got {value!r}")
        return value
    if base is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise SchemaError(msg_type, name, f"expected an integer, got {_short(value)}")
        lo, hi = _int_range(name)
        if not lo <= value <= hi:
            raise SchemaError(msg_type, name, f"out of range [{lo}, {hi}], got {_short(value)}")
        return value
    if base is float:
        return _finite(msg_type, name, value)
    if base is str:
        if not isinstance(value, str):
            raise SchemaError(msg_type, name, f"expected a string, got {value!r}")
        return value
    if get_origin(base) is Literal:
        allowed = get_args(base)
        if value not in allowed:
            raise SchemaError(msg_type, name, f"expected one of {list(allowed)}, got {value!r}")
        return value
    if get_origin(base) is tuple:
        n = len(get_args(base))
        if isinstance(value, str | bytes) or not hasattr(value, "__len__"):
            raise SchemaError(msg_type, name, f"expected {n} numbers, got {value!r}")
        if len(value) != n:
            raise SchemaError(msg_type, name, f"expected {n} numbers, got {len(value)}")
        return tuple(_finite(msg_type, f"{name}[{i}]", v) for i, v in enumerate(value))
    raise TypeError(f"unsupported field type {tp} for {msg_type}.{name}")


def _short(value: Any) -> str:
    """A value for a one-line error: a hostile one can be megabytes long."""
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _finite(msg_type: str, name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        try:  # numpy scalars
            value = float(value)
        except (TypeError, ValueError):
            raise SchemaError(msg_type, name, f"expected a number, got {_short(value)}") from None
    try:
        value = float(value)
    except OverflowError:  # an integer of 400 digits in a float field
        raise SchemaError(msg_type, name, f"out of range, got {_short(value)}") from None
    if not math.isfinite(value):
        raise SchemaError(msg_type, name, f"must be finite, got {value}")
    return value


def _json_type(name: str, tp: Any) -> dict[str, Any]:
    base, optional = _unwrap_optional(tp)
    if base is bool:
        out: dict[str, Any] = {"type": "boolean"}
    elif base is int:
        lo, hi = _int_range(name)
        out = {"type": "integer", "minimum": lo, "maximum": hi}
    elif base is float:
        out = {"type": "number"}
    elif base is str:
        out = {"type": "string"}
    elif get_origin(base) is Literal:
        out = {"type": "string", "enum": list(get_args(base))}
    elif get_origin(base) is tuple:
        n = len(get_args(base))
        out = {"type": "array", "items": {"type": "number"}, "minItems": n, "maxItems": n}
    else:
        raise TypeError(f"unsupported field type {tp}")
    if optional:
        out["type"] = [out["type"], "null"]
        if "enum" in out:
            out["enum"] = [*out["enum"], None]
    return out


def describe(text: str) -> dict[str, str]:
    """Field metadata: ``field(metadata=describe("..."))`` puts text in the JSON Schema."""
    return {"description": text}


@dataclasses.dataclass(frozen=True, slots=True)
class Message:
    """Base of every bus message. Subclasses are frozen dataclasses."""

    # Name used in JSON Schema titles and MCAP schema records, e.g. "liveris.UavState".
    SCHEMA_NAME: ClassVar[str] = "liveris.Message"
    # The largest payload accepted. A state is about 450 bytes; types that carry a
    # pattern (one character per element) raise it.
    MAX_PAYLOAD_BYTES: ClassVar[int] = 4096

    # (field, bound): |value| (each component of a vector) at most bound. Far beyond
    # any flight: past these a value is a unit or parsing error upstream, and a huge one
    # makes what is computed from it non-finite (a pose at 1e200 m gave NaN dB).
    LIMITS: ClassVar[tuple[tuple[str, float], ...]] = ()

    # The field holding the message's own time: encoded a second time as ``stamp``,
    # {sec, nsec} as Foxglove's schemas hold times. A time in ns since the epoch is
    # past 2**53, where a JSON reader with only doubles (JavaScript, so Foxglove)
    # rounds it to 256 ns; sec and nsec each stay below 2**53 and are read exactly.
    STAMP_FIELD: ClassVar[str | None] = None

    def __post_init__(self) -> None:
        for name, checker in _checkers(type(self)):
            object.__setattr__(self, name, checker(getattr(self, name)))
        for name, limit in self.LIMITS:
            value = getattr(self, name)
            if value is not None and any(abs(v) > limit for v in _components(value)):
                raise SchemaError(type(self).__name__, name, f"out of range (|value| <= {limit:g})")
        self.check()

    def check(self) -> None:
        """Cross-field rules; subclasses raise SchemaError(type, field, problem)."""

    # --- encoding -------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in _field_names(type(self))}

    def encode(self) -> bytes:
        d = self.to_dict()
        if self.STAMP_FIELD is not None and d[self.STAMP_FIELD] is not None:
            d[STAMP] = stamp_of(d[self.STAMP_FIELD])
        return _ENCODER.encode(d).encode()

    @classmethod
    def from_dict(cls, obj: Any) -> Self:
        name = cls.__name__
        if not isinstance(obj, dict):
            raise SchemaError(name, None, f"expected a JSON object, got {type(obj).__name__}")
        if STAMP in obj and cls.STAMP_FIELD is not None:
            obj = dict(obj)
            _check_stamp(name, obj.pop(STAMP), obj.get(cls.STAMP_FIELD), cls.STAMP_FIELD)
        names, required = _field_sets(cls)
        if not obj.keys() <= names:
            raise SchemaError(name, sorted(obj.keys() - names)[0], "unknown field")
        if not required <= obj.keys():
            missing = [f.name for f in dataclasses.fields(cls) if f.name in required - obj.keys()]
            raise SchemaError(name, missing[0], "is missing")
        return cls(**obj)

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview | str) -> Self:
        """The message in a payload; any bad payload raises SchemaError, nothing else."""
        name = cls.__name__
        if len(payload) > cls.MAX_PAYLOAD_BYTES:
            raise SchemaError(
                name, None, f"{len(payload)} bytes, more than {cls.MAX_PAYLOAD_BYTES}"
            )
        try:
            text = payload if isinstance(payload, str) else bytes(payload).decode("utf-8")
        except UnicodeDecodeError as exc:
            problem = f"not valid JSON (not UTF-8: {exc.reason} at byte {exc.start})"
            raise SchemaError(name, None, problem) from None
        # Counted, not parsed: no string field of a message holds a bracket.
        containers = text.count("[") + text.count("{")
        if containers > _max_containers(cls):
            raise SchemaError(
                name, None, f"{containers} arrays/objects, at most {_max_containers(cls)}"
            )
        try:
            obj = _DECODER.decode(text)
        except (ValueError, RecursionError) as exc:
            raise SchemaError(name, None, f"not valid JSON ({_short(str(exc))})") from None
        try:
            return cls.from_dict(obj)
        except SchemaError:
            raise
        except (ArithmeticError, TypeError, ValueError) as exc:
            # A check that meets a value no field rule foresaw: still the payload's fault.
            raise SchemaError(name, None, f"{type(exc).__name__}: {_short(str(exc))}") from None

    # --- schema ---------------------------------------------------------------------
    @classmethod
    def json_schema(cls) -> dict[str, Any]:
        hints = _hints(cls)
        props: dict[str, Any] = {}
        required: list[str] = []
        for f in dataclasses.fields(cls):
            prop = _json_type(f.name, hints[f.name])
            if "description" in f.metadata:
                prop["description"] = f.metadata["description"]
            props[f.name] = prop
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                required.append(f.name)
        if cls.STAMP_FIELD is not None:  # written on every message, optional on reading
            props[STAMP] = {
                "type": "object",
                "description": f"{cls.STAMP_FIELD} as seconds and nanoseconds, exact in "
                "any JSON reader (the ns integer is past 2**53)",
                "properties": {
                    "sec": {"type": "integer", "minimum": 0, "maximum": TIME_MAX_NS // NS_PER_S},
                    "nsec": {"type": "integer", "minimum": 0, "maximum": NS_PER_S - 1},
                },
                "required": ["sec", "nsec"],
                "additionalProperties": False,
            }
        return {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": cls.SCHEMA_NAME,
            "description": (cls.__doc__ or "").strip().splitlines()[0],
            "type": "object",
            "properties": props,
            "required": required,
            "additionalProperties": False,
        }


STAMP = "stamp"
NS_PER_S = 1_000_000_000


def stamp_of(t_ns: int) -> dict[str, int]:
    """A time in ns as {sec, nsec}, as Foxglove's schemas hold times."""
    sec, nsec = divmod(t_ns, NS_PER_S)
    return {"sec": sec, "nsec": nsec}


def _check_stamp(msg_type: str, stamp: Any, t_ns: Any, field: str) -> None:
    """A stamp must be {sec, nsec} and say the same time as its field: a message
    whose two times disagree is refused, not resolved one way or the other."""
    if (
        not isinstance(stamp, dict)
        or stamp.keys() != {"sec", "nsec"}
        or not all(type(v) is int for v in stamp.values())
    ):
        raise SchemaError(msg_type, STAMP, "expected {sec, nsec} integers")
    if not 0 <= stamp["nsec"] < NS_PER_S:
        raise SchemaError(msg_type, STAMP, "nsec must be in 0..999999999")
    if type(t_ns) is not int or stamp["sec"] * NS_PER_S + stamp["nsec"] != t_ns:
        raise SchemaError(msg_type, STAMP, f"says another time than {field}")


def _components(value: Any) -> tuple[float, ...]:
    return value if isinstance(value, tuple) else (value,)


# Built once: json.dumps/loads with options build a new coder on every call.
_ENCODER = json.JSONEncoder(allow_nan=False, separators=(",", ":"))
_DECODER = json.JSONDecoder(parse_constant=_reject_constant)
_NAMES: dict[type, tuple[str, ...]] = {}


def _field_names(cls: type) -> tuple[str, ...]:
    names = _NAMES.get(cls)
    if names is None:
        names = _NAMES[cls] = tuple(f.name for f in dataclasses.fields(cls))
    return names


_HINTS: dict[type, dict[str, Any]] = {}
_CHECKERS: dict[type, list[tuple[str, Any]]] = {}


_FIELD_SETS: dict[type, tuple[frozenset[str], frozenset[str]]] = {}


def _field_sets(cls: type) -> tuple[frozenset[str], frozenset[str]]:
    sets = _FIELD_SETS.get(cls)
    if sets is None:
        fields = dataclasses.fields(cls)
        sets = (
            frozenset(f.name for f in fields),
            frozenset(
                f.name
                for f in fields
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
            ),
        )
        _FIELD_SETS[cls] = sets
    return sets


_CONTAINERS: dict[type, int] = {}


def _max_containers(cls: type) -> int:
    """The object itself, its stamp, and one array per vector field."""
    n = _CONTAINERS.get(cls)
    if n is None:
        hints = _hints(cls)
        n = _CONTAINERS[cls] = (
            1
            + (cls.STAMP_FIELD is not None)
            + sum(
                get_origin(_unwrap_optional(hints[f.name])[0]) is tuple
                for f in dataclasses.fields(cls)
            )
        )
    return n


def _checkers(cls: type) -> list[tuple[str, Any]]:
    checkers = _CHECKERS.get(cls)
    if checkers is None:
        hints = _hints(cls)
        checkers = [
            (f.name, _compile(cls.__name__, f.name, hints[f.name])) for f in dataclasses.fields(cls)
        ]
        _CHECKERS[cls] = checkers
    return checkers


def _hints(cls: type) -> dict[str, Any]:
    hints = _HINTS.get(cls)
    if hints is None:
        hints = typing.get_type_hints(cls, include_extras=False)
        _HINTS[cls] = hints
    return hints


BITS_RE = re.compile(r"[01]+")
HEX_RE = re.compile(r"[0-9A-F]+")

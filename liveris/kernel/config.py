"""Configuration: TOML read once at the edge into frozen dataclasses.

A file has one table per service (``[predictor]``, ``[optimizer]``, ``[ris_driver]``,
``[mav_ingest]``, ``[recorder]``) and ``[zenoh]`` for the bus; keys are the
dataclass fields. Unknown keys, wrong types and invalid values raise ConfigError
naming ``section.field``, and a table that no service reads names those that are
(``TABLES``); the CLI turns that into one line and exit code 2. Settings go out again
(a status answer, a flight's metadata) as ``public_settings``, their secrets left out,
and into a file as ``toml_text`` writes them (the tables ``declare.dump`` gives), which
this reader reads back equal.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin

from liveris.errors import LiverisError, UsageError

T = TypeVar("T")


class ConfigError(LiverisError, ValueError):
    """One line naming the file, the field and what is wrong."""


# Every top-level table a service reads (liveris.apps.registry.known_tables, which
# tests/services/test_declarations.py holds this against): one file may serve every
# service of a host, so a service knows the others' tables too. Any other is a
# misspelling ([predicter], [ris-driver]) that nothing would ever read.
TABLES = frozenset(
    {
        "zenoh",
        "mav_ingest",
        "predictor",
        "optimizer",
        "ris",
        "ris_driver",
        "recorder",
        "view",
        "replay",
        "sim_uav",
        "sim_ris",
        "sim_vna",
    }
)


def load_toml(path: str | Path | None) -> dict[str, Any]:
    """A configuration file, its top-level tables checked against ``TABLES``."""
    if path is None:
        return {}
    doc = _read_toml(path)
    for key, value in doc.items():
        if key not in TABLES:
            raise ConfigError(f"{path}: {unknown_key(key, value, sorted(TABLES))}")
    return doc


def unknown_key(
    key: str, value: Any, tables: list[str], settings: Any = (), within: str = ""
) -> str:
    """The error of a key that no one reads: an unknown table names the known ones (and
    the likeliest meant), an unknown setting the known settings."""
    name = f"{within}.{printable(key)}" if within else printable(key)
    if isinstance(value, dict):
        known = ", ".join(f"[{within + '.' if within else ''}{t}]" for t in tables) or "none"
        close = difflib.get_close_matches(key, tables, n=1)
        meant = f"; did you mean [{within + '.' if within else ''}{close[0]}]?" if close else ""
        return f"unknown table [{name}]{meant} (known: {known})"
    if not within:
        return f"{name}: a setting outside any table (tables: {', '.join(tables)})"
    return f"{name}: unknown setting (known: {', '.join(settings)})"


def _read_toml(path: str | Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not valid TOML (not UTF-8)") from None
    except RecursionError:  # tomllib parses nested arrays and tables recursively
        raise ConfigError(f"{path}: not valid TOML (nested too deep)") from None
    except ValueError as exc:  # an integer of more digits than int() converts
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None


# --- writing ---------------------------------------------------------------------------
# A TOML integer is 64-bit (TOML 1.0, Integer); a larger one is refused, not rounded.
_INT64 = range(-(2**63), 2**63)
_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")
# What a basic string must escape (TOML 1.0, String): the quote, the backslash and the
# control characters but tab; DEL included.
_ESCAPES = {'"': '\\"', "\\": "\\\\", "\b": "\\b", "\n": "\\n", "\f": "\\f", "\r": "\\r"}


def toml_text(doc: dict[str, Any], comment: str = "") -> str:
    """``doc`` as TOML that ``tomllib`` reads back equal (tuples as lists): its values
    tables (dicts) of str, int, bool, float (its exact repr), lists or tuples of those,
    and tables; anything else is refused: TypeError for a type (a bug), ConfigError
    naming its key for a value TOML cannot hold (a file name that is no UTF-8 text)."""
    lines = [f"# {line}".rstrip() for line in comment.splitlines()]
    _toml_table(doc, (), lines)
    return "\n".join(lines).lstrip("\n") + "\n"


def _toml_table(table: dict[str, Any], path: tuple[str, ...], lines: list[str]) -> None:
    if not isinstance(table, dict):
        raise TypeError(f"{'.'.join(path) or 'the document'}: a table, got {type(table).__name__}")
    where = ".".join(path)
    if path:  # every table has its header: an empty one reads back as an empty table
        lines += ["", f"[{'.'.join(map(_toml_key, path))}]"]
    for key, value in table.items():
        if not isinstance(key, str):
            raise TypeError(f"{where}: a key {key!r} that is no string")
        if not isinstance(value, dict):
            if not path:
                raise TypeError(f"{key}: a setting outside any table")
            lines.append(f"{_toml_key(key)} = {_toml_value(f'{where}.{key}', value)}")
    for key, value in table.items():
        if isinstance(value, dict):
            _toml_table(value, (*path, key), lines)


def _toml_key(key: str) -> str:
    return key if _BARE_KEY.fullmatch(key) else _toml_string(key, key)


def _toml_value(where: str, value: Any) -> str:
    if isinstance(value, bool):  # before int: True is an int too
        return "true" if value else "false"
    if isinstance(value, int):
        if value not in _INT64:
            raise ConfigError(f"{where}: {value} is past a TOML integer (64 bits)")
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):  # settings refuse them, and nan never reads back equal
            raise ConfigError(f"{where}: must be finite, got {value}")
        # the shortest text that reads back as this very double (float's own: a numpy
        # float's repr is "np.float64(...)")
        return float.__repr__(value)
    if isinstance(value, str):
        return _toml_string(where, value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(f"{where}[{i}]", v) for i, v in enumerate(value)) + "]"
    raise TypeError(f"{where}: no TOML value for a {type(value).__name__}")


def _toml_string(where: str, text: str) -> str:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:  # a lone surrogate: a file name's bytes that are no UTF-8
        raise ConfigError(f"{where}: not UTF-8 text, which TOML must be: {text[:60]!r}") from None
    out = []
    for c in text:
        if c in _ESCAPES:
            out.append(_ESCAPES[c])
        elif c != "\t" and (c < " " or c == "\x7f"):
            out.append(f"\\u{ord(c):04X}")
        else:
            out.append(c)
    return '"' + "".join(out) + '"'


# --- reading ----------------------------------------------------------------------------
def _convert(where: str, tp: Any, value: Any) -> Any:
    origin = get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        if value is None:
            return None
        if len(args) == 1:
            return _convert(where, args[0], value)
        # float | Literal["auto"]: the first alternative that takes the value
        for arg in sorted(args, key=lambda a: get_origin(a) is not Literal):
            try:
                return _convert(where, arg, value)
            except ConfigError:
                pass
        raise ConfigError(f"{where}: {' or '.join(map(_describe, args))}, got {_show(value)}")
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):  # built from its own table (liveris.kernel.declare)
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table")
        return build(tp, value, where)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {_show(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {_show(value)}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {_show(value)}")
        try:
            value = float(value)
        except OverflowError:  # an integer of 400 digits
            raise ConfigError(f"{where}: too large to be a number") from None
        if not math.isfinite(value):
            raise ConfigError(f"{where}: must be finite, got {value}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {_show(value)}")
        return value
    if origin is Literal:
        if value not in get_args(tp):
            allowed = ", ".join(map(str, get_args(tp)))
            raise ConfigError(f"{where}: expected one of {allowed}, got {_show(value)}")
        return value
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {_show(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(f"{where}[{i}]", args[0], v) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(
            _convert(f"{where}[{i}]", a, v)
            for i, (a, v) in enumerate(zip(args, value, strict=True))
        )
    raise TypeError(f"{where}: unsupported config type {tp}")


def _plain_type(tp: Any) -> Any:
    """X for X | None (a table that may be left out)."""
    args = [a for a in get_args(tp) if a is not type(None)]
    if get_origin(tp) in (typing.Union, types.UnionType) and len(args) == 1:
        return args[0]
    return tp


def _describe(tp: Any) -> str:
    if get_origin(tp) is Literal:
        return " or ".join(map(str, get_args(tp)))
    return {float: "a number", int: "an integer", str: "a string", bool: "true or false"}.get(
        tp, str(tp)
    )


def build(cls: type[T], table: dict[str, Any], section: str) -> T:
    """cls(**table) with every field checked; errors name section.field."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    for key, value in table.items():
        if key not in fields:
            # its own nested tables; one of declare.table's is a top-level table
            tables = [
                k
                for k, f in fields.items()
                if dataclasses.is_dataclass(_plain_type(hints[k]))
                and "liveris.table" not in f.metadata
            ]
            raise ConfigError(unknown_key(key, value, tables, fields, section))
    # A tool's settings are of no table (section ""): their errors name the field.
    where = f"{section}." if section else ""
    kwargs = {k: _convert(where + k, hints[k], v) for k, v in table.items()}
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (ValueError, TypeError) as exc:
        text = str(exc)
        # Dataclass checks name their own field; prefix the section once.
        raise ConfigError(f"{section}.{text}" if not text.startswith(section) else text) from None


def _show(value: Any) -> str:
    """A value in an error line: repr (one line), cut to a readable length."""
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def printable(key: str) -> str:
    """A TOML key as one line: a quoted key may hold a newline or control characters,
    which would make a one-line error two (or forge a line of the log)."""
    return key if key.isprintable() and len(key) <= 64 else repr(key[:64])


def require_positive(
    obj: object, *names: str, allow_zero: bool = False, at_most: float = math.inf
) -> None:
    """For a dataclass's __post_init__: each named field a finite number > 0 (or >= 0),
    and at most ``at_most`` (a duration turned into nanoseconds must stay a number)."""
    for name in names:
        v = getattr(obj, name)
        if not (math.isfinite(v) and (v >= 0 if allow_zero else v > 0)):
            raise ValueError(f"{name}: must be {'>= 0' if allow_zero else 'positive'}, got {v}")
        if v > at_most:
            raise ValueError(f"{name}: must be at most {at_most:g}, got {v:g}")


# Serial line rates accepted for any device: the FT231X's and a Pixhawk's USB both stay
# far below; 0 has no wire time at all, and a huge one none either.
MAX_BAUD = 12_000_000

# The longest duration a command-line option may give: a month, far past any flight or
# wait, and still a number once in nanoseconds.
MAX_SECONDS = 30 * 86400.0


def seconds(text: str) -> float:
    """argparse type: a duration, 0 to MAX_SECONDS seconds."""
    import argparse

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not (math.isfinite(value) and 0 <= value <= MAX_SECONDS):
        raise argparse.ArgumentTypeError(f"seconds from 0 to {MAX_SECONDS:g}, got {text!r}")
    return value


def section(doc: dict[str, Any], name: str) -> dict[str, Any]:
    table = doc.get(name, {})
    if not isinstance(table, dict):
        raise ConfigError(f"{name}: expected a table")
    return table


# A host name or an IPv4 address (compose's service names, which its DNS resolves,
# may hold "_").
HOST_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_\-]{0,62}(?:\.[A-Za-z0-9_\-]{1,63})*\.?")


def host_port(text: str) -> tuple[str, int]:
    """HOST:PORT (a network address of a flight controller or a ground station): a
    name or an IPv4 address (pymavlink's and the fakes' sockets are IPv4), port
    1-65535; ValueError otherwise, before any socket is made (pymavlink's int() of the
    port failed at every reopen, for ever)."""
    host, sep, port = text.rpartition(":")
    if not (sep and host and port.isascii() and port.isdigit() and 0 < int(port) < 65536):
        raise ValueError(f"expected HOST:PORT with a port 1-65535, got {text[:60]!r}")
    if not HOST_NAME.fullmatch(host):
        raise ValueError(f"expected HOST:PORT with a host name or IPv4 address, got {text[:60]!r}")
    return host, int(port)


def file_in_the_way(folder: str | Path) -> Path | None:
    """The file that stands where ``folder`` or one of its parents would be (so a
    folder cannot be made there), or None."""
    folder = Path(folder)
    first = next((p for p in (folder, *folder.parents) if exists(p)), None)
    return first if first is not None and not first.is_dir() else None


def make_folder(path: str | Path, flag: str = "--out") -> Path:
    """An output folder, made if missing: a file there, or a path that cannot be one, is
    one line naming the flag before anything is computed."""
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"{flag} {out}: cannot make the folder ({exc.strerror or exc})") from None
    return out


def is_file(path: str | Path) -> bool:
    """Path.is_file, and False for a name the system refuses (longer than 255 bytes)."""
    try:
        return Path(path).is_file()
    except OSError:
        return False


def exists(path: str | Path) -> bool:
    """Path.exists, and False for a name the system refuses (longer than 255 bytes)."""
    try:
        return Path(path).exists()
    except OSError:
        return False


# Never shown, recorded or sent: a password (zenoh's usrpwd), a key or a token.
SECRET_WORDS = ("password", "secret", "token", "credential", "private_key")


def public_settings(settings: object) -> dict[str, Any]:
    """A settings dataclass as JSON values (tables nested), secrets left out: what a
    service tells whoever asks its status, and the recorder writes into the flight."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(settings):  # type: ignore[arg-type]
        if any(word in f.name.lower() for word in SECRET_WORDS):
            continue
        out[f.name] = _public(getattr(settings, f.name))
    return out


def _public(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return public_settings(value)
    if isinstance(value, (tuple, list)):
        return [_public(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _public(v) for k, v in value.items()}
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)  # a Path, an enum

"""One declaration per verb: a service's settings type, its flags and its keys; a
tool's settings type and its run.

A verb's settings are one frozen dataclass, read once at the edge (docs/layout.md):

- a field made with ``setting(default, help=...)`` has a command-line flag, named after
  the field (``max_rate_hz`` is ``--max-rate-hz``) unless ``flag=`` names it, with a
  one-letter alias if ``short=`` gives one (``-o``); its type, its ``choices`` when the
  annotation is a ``Literal`` and its count of values when it is a tuple (``tuple[str,
  ...]`` repeatable, ``tuple[float, float, float]`` three) come from the annotation;
  its help says the default. Without a default the flag must be given; a
  ``positional`` one is an argument, optional when it has a default;
- a field made with ``table(name, cls)`` is another settings dataclass read from the
  top-level TOML table ``[name]``: the ``[ris]`` table is one for the optimizer and the
  driver, so that the driver's static fallback is the optimizer's static pattern; a
  composite (``liveris chain``) holds its parts this way, each from its own table, and
  a tool takes some of a service's flags this way (``flags=``: ``liveris propagate``
  has the predictor's ``--t-pred`` and ``--method``);
- any other field is a TOML setting only.

From a ``ServiceSpec`` the runner builds the parser, reads the TOML file and the flags
into the settings (a bad value is one line naming ``table.field``, or the flag that
gave it, before anything starts), and the apps assemble ``chain``, ``up``'s checks and
the topology table. A ``ToolSpec`` is read the same way from its flags alone (a tool
reads no TOML table; one on the bus reads ``[zenoh]`` for its bus options). ``dump``
goes the other way: the TOML tables that ``load`` reads settings back from (the demo's
config.toml, one file for every process it starts).
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Generic, Literal, TypeVar, get_args, get_origin

from liveris.kernel.config import ConfigError, build, printable, section

if typing.TYPE_CHECKING:
    from liveris.kernel.options import BusOptions
    from liveris.kernel.service import Service

C = TypeVar("C")
_SETTING = "liveris.setting"
_TABLE = "liveris.table"
_ONLY = "liveris.table.flags"
MISSING: Any = dataclasses.MISSING


@dataclass(frozen=True, slots=True)
class _Setting:
    help: str
    flag: str | None
    metavar: str | tuple[str, ...] | None
    positional: bool
    short: str | None
    append: bool


def setting(
    default: Any = MISSING,
    *,
    help: str,
    flag: str | None = None,
    metavar: str | tuple[str, ...] | None = None,
    positional: bool = False,
    short: str | None = None,
    append: bool = False,
) -> Any:
    """A field with a command-line flag (``short``: its one-letter alias, ``-o``), or a
    positional argument with ``positional``. Without a default the command line must
    give it; a positional one with a default may be left out (``liveris schema [NAME]``).
    A repeatable flag (a ``tuple[X, ...]``) takes values until the next flag, or with
    ``append`` one value each time it is given (``--listen A --listen B``, as the bus
    flags)."""
    if short is not None and not (len(short) == 2 and short[0] == "-" and short[1] != "-"):
        raise TypeError(f"short={short!r}: a one-letter alias, e.g. -o")
    meta = {_SETTING: _Setting(help, flag, metavar, positional, short, append)}
    if default is MISSING:
        return dataclasses.field(metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def table(name: str, cls: type, flags: tuple[str, ...] | None = None) -> Any:
    """A field read from the top-level TOML table ``[name]`` (shared, or a part); with
    ``flags``, only those of its fields' flags are taken (a tool that has two of a
    service's: ``liveris propagate --t-pred --method``)."""
    if flags is not None:
        unknown = set(flags) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise TypeError(f"table {name}: {cls.__name__} has no {', '.join(sorted(unknown))}")
    return dataclasses.field(default_factory=cls, metadata={_TABLE: name, _ONLY: flags})


def lossless() -> Any:
    """The ``lossless`` setting of a service that may shed outputs: BLOCK instead of
    DROP, and every input taken (replays, where every output is wanted)."""
    return setting(
        False, help="never shed outputs under load (replays); live flights want the newest"
    )


@dataclass(frozen=True, slots=True)
class Flag:
    """One command-line flag and the (table, field) settings it sets."""

    option: str
    dest: str
    annotation: Any
    help: str
    metavar: str | tuple[str, ...] | None
    positional: bool
    targets: tuple[tuple[str, str], ...]
    default: Any = None
    short: str | None = None
    append: bool = False

    @property
    def required(self) -> bool:
        return self.default is MISSING

    def add_to(self, parser: argparse.ArgumentParser | Any) -> None:
        kwargs = _argparse_kwargs(self.annotation, self.default)
        if self.append:
            if kwargs.get("action") != "extend":
                raise TypeError(f"{self.option}: append is for a repeatable flag (tuple[X, ...])")
            kwargs = {"type": kwargs["type"], "action": "append"}
        if self.metavar:
            kwargs["metavar"] = self.metavar
        if self.positional:
            if not self.required:  # an argument that may be left out: its default stands
                if "nargs" in kwargs:
                    raise TypeError(f"{self.dest}: an optional argument takes one value")
                kwargs.update(nargs="?", default=self.default)
            parser.add_argument(self.dest, help=self.help, **kwargs)
        else:
            # Left out, a flag is absent (argparse.SUPPRESS): the TOML table's value or
            # the dataclass default stands, and the error of a bad one names the flag.
            parser.add_argument(
                *([self.short] if self.short else []),
                self.option,
                dest=self.dest,
                help=self.help,
                default=argparse.SUPPRESS,
                required=self.required,
                **kwargs,
            )


def _plain(annotation: Any) -> Any:
    """X for X | None."""
    if get_origin(annotation) in (typing.Union, types.UnionType):
        args = [a for a in get_args(annotation) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return annotation


def _argparse_kwargs(annotation: Any, default: Any) -> dict[str, Any]:
    tp = _plain(annotation)
    if tp is bool:  # the flag turns the default over (--scaled-imu: highres_imu false)
        return {"action": "store_const", "const": not default}
    if get_origin(tp) is Literal:
        return {"choices": get_args(tp)}
    if get_origin(tp) is tuple:
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            # repeatable: --out A --out B is both, as --out A B (the last alone lost one)
            return {"nargs": "+", "type": args[0], "action": "extend"}
        if len(set(args)) == 1:  # a fixed count: --ris-pose X Y Z ROLL PITCH YAW
            return {"nargs": len(args), "type": args[0]}
    if get_origin(tp) in (typing.Union, types.UnionType):
        return {"type": _number_or_words(tp)}
    if tp in (int, float, str):
        return {"type": tp}
    raise TypeError(f"no flag for a setting of type {annotation}")


def _number_or_words(tp: Any) -> Callable[[str], Any]:
    """float | Literal["auto"]: one of the words, else a number."""
    words = [w for a in get_args(tp) if get_origin(a) is Literal for w in get_args(a)]
    numeric = [a for a in get_args(tp) if a in (int, float)]

    def parse(text: str) -> Any:
        if text in words:
            return text
        try:
            return numeric[0](text)
        except (ValueError, IndexError):
            raise argparse.ArgumentTypeError(
                f"expected a number or {' or '.join(words)}, got {text!r}"
            ) from None

    parse.__name__ = "number"
    return parse


def _default_text(f: dataclasses.Field[Any]) -> str:
    if f.default is dataclasses.MISSING or f.default in (None, ()) or isinstance(f.default, bool):
        return ""
    values = f.default if isinstance(f.default, tuple) else (f.default,)
    shown = " ".join(f"{v:g}" if isinstance(v, float) else str(v) for v in values)
    return f" (default {shown})"


def flags_of(
    cls: type, name: str, renames: Mapping[tuple[str, str], str] | None = None
) -> list[Flag]:
    """The flags of settings ``cls`` read from table ``name``, its tables' included;
    two fields that derive the same flag share it (it sets both), and must agree on
    its type (``renames`` gives one of them its own name, e.g. ``--fc-device``)."""
    renames = renames or {}
    hints = typing.get_type_hints(cls)
    found: list[Flag] = []
    for f in dataclasses.fields(cls):
        if _TABLE in f.metadata:
            sub = f.metadata[_TABLE]
            theirs = flags_of(hints[f.name], sub, renames)
            if (only := f.metadata.get(_ONLY)) is not None:
                theirs = [fl for fl in theirs if fl.targets[0] in {(sub, n) for n in only}]
            found += theirs
            continue
        meta = f.metadata.get(_SETTING)
        if meta is None:
            continue
        option = renames.get((name, f.name)) or meta.flag or "--" + f.name.replace("_", "-")
        found.append(
            Flag(
                option=option,
                dest=f.name if meta.positional else option.lstrip("-").replace("-", "_"),
                annotation=hints[f.name],
                help=meta.help + _default_text(f),
                metavar=meta.metavar,
                positional=meta.positional,
                targets=((name, f.name),),
                default=f.default,
                short=meta.short,
                append=meta.append,
            )
        )
    merged: dict[str, Flag] = {}
    for flag in found:
        other = merged.get(flag.option)
        if other is None:
            merged[flag.option] = flag
        elif other.annotation != flag.annotation or other.help != flag.help:
            # one flag for two settings only where they mean the same (--lossless)
            raise TypeError(
                f"{flag.option}: {other.targets[0]} and {flag.targets[0]} differ; rename one"
            )
        else:
            targets = tuple(dict.fromkeys(other.targets + flag.targets))
            merged[flag.option] = dataclasses.replace(other, targets=targets)
    return list(merged.values())


def given_from(flags: list[Flag], args: argparse.Namespace) -> dict[tuple[str, str], Any]:
    """What the command line gave, by (table, field): a flag left out is absent, so
    the TOML table's value or the default stands."""
    return {
        target: getattr(args, flag.dest)
        for flag in flags
        if hasattr(args, flag.dest)
        for target in flag.targets
    }


def load(
    cls: type[C],
    name: str | None,
    doc: Mapping[str, Any],
    given: Mapping[tuple[str, str], Any] | None = None,
) -> C:
    """Settings ``cls`` from TOML table ``name`` of ``doc`` and its tables, with the
    command line's values (``given``, by (table, field)) over them."""
    given = given or {}
    own = dict(section(dict(doc), name)) if name else {}
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    for f in fields.values():
        if _TABLE in f.metadata:
            sub = f.metadata[_TABLE]
            theirs = {g.name for g in dataclasses.fields(hints[f.name])}
            for key in own:
                if key == f.name or (key in theirs and key not in fields):
                    raise ConfigError(
                        f"{name}.{printable(key)}: a setting of [{sub}] (shared), not of [{name}]"
                    )
            own[f.name] = load(hints[f.name], sub, doc, given)
    for (tbl, key), value in given.items():
        if tbl == (name or ""):  # a tool's own settings are of no table (flags_of's "")
            own[key] = value
    return build(cls, own, name or "")


def dump(*parts: tuple[str, object]) -> dict[str, Any]:
    """The TOML document (liveris.kernel.config.toml_text writes it) from which
    ``load(type(settings), name, doc)`` reads each ``(name, settings)`` back equal: its
    own table, its nested settings as sub-tables, its shared tables (``table()``) at the
    top, once for all who share them. A shared table two of them hold differently, or
    a None that is not its field's default (TOML has no null), is refused (ValueError)."""
    doc: dict[str, Any] = {}
    for name, settings in parts:
        _dump_into(doc, name, settings)
    return doc


def _dump_into(doc: dict[str, Any], name: str, settings: object) -> None:
    own: dict[str, Any] = {}
    for f in dataclasses.fields(settings):  # type: ignore[arg-type]
        value = getattr(settings, f.name)
        if _TABLE in f.metadata:
            _dump_into(doc, f.metadata[_TABLE], value)
        elif (plain := _plain_value(f"{name}.{f.name}", f, value)) is not None:
            own[f.name] = plain
    if name in doc and doc[name] != own:
        raise ValueError(f"[{name}]: two different tables of it, one file has one")
    doc[name] = own


def _plain_value(where: str, f: dataclasses.Field[Any], value: Any) -> Any:
    """A setting's value as a TOML value: a nested settings dataclass a table; None
    (left out: the field's default stands) only where it is the default."""
    if value is None:
        if f.default is not None:
            raise ValueError(f"{where}: None, which TOML cannot hold, and not its default")
        return None
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {
            g.name: v
            for g in dataclasses.fields(value)
            if (v := _plain_value(f"{where}.{g.name}", g, getattr(value, g.name))) is not None
        }
    return value


@dataclass(frozen=True)
class ServiceSpec(Generic[C]):
    """What the runner needs to start a service, and the apps to compose one."""

    verb: str
    summary: str
    settings: type[C]
    # The service's own TOML table (None: a composite, whose parts have theirs).
    table: str | None
    publishes: tuple[str, ...]
    subscribes: tuple[str, ...]
    make: Callable[[C, BusOptions], Service]
    # Subscribed for a feedback loop, not as an input: the predictor's ris/applied
    # (the driver's delays, --t-pred auto). Neither needs a publisher nor orders a start.
    feedback: tuple[str, ...] = ()
    renames: Mapping[tuple[str, str], str] = dataclasses.field(default_factory=dict)
    # Given a router and no mode, a client (the replay: a peer links to each service
    # once it hears of them, and samples put while the routes moved were lost).
    client_with_router: bool = False
    # Flags of a shared table that mean nothing to this service (sim-vna: --solver).
    without: frozenset[str] = frozenset()
    # How much nicer than the flight's services it runs by default (--nice): the view,
    # which shares a host with them, yields them the CPU.
    nice: int = 0
    # A bus of its own, from its settings alone (the router: its flags or a zenoh
    # configuration file): no bus flags, no [zenoh] table, no config file.
    own_bus: Callable[[C], BusOptions] | None = None

    def flags(self) -> list[Flag]:
        found = flags_of(self.settings, self.table or "", self.renames)
        return [f for f in found if f.option not in self.without]

    def tables(self) -> set[str]:
        return tables_of(self.settings, self.table)

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        for flag in self.flags():
            flag.add_to(parser)

    def load(self, doc: Mapping[str, Any], args: argparse.Namespace) -> C:
        return load_flags(self.settings, self.table, doc, self.flags(), args)


@dataclass(frozen=True)
class ToolSpec(Generic[C]):
    """A verb that is no service: a one-shot tool (``liveris solve``), the deployment
    (``liveris up``), the operator's view of the bus (``liveris status``). Its settings
    come from its flags alone, checked as a service's are (a bad value is one line
    naming the flag) before ``run`` is called with them."""

    verb: str
    summary: str  # its line in the list of ``liveris --help``
    description: str  # what ``liveris <verb> --help`` says first
    settings: type[C]
    # run(settings), or run(settings, bus) for a tool on the bus: its exit code
    run: Callable[..., int]
    # On the bus: it takes the bus flags, and gets BusOptions as this zenoh user (the
    # "{service}" of a password_file): status, echo and hz are the "operator".
    bus_user: str | None = None
    # A check's line in the flags' words where it names fields anywhere in it, not
    # only first (liveris import: "give at least one of --bin, --mcs, --vna, --ris-log").
    in_flags: Callable[[str], str] | None = None

    def flags(self) -> list[Flag]:
        return flags_of(self.settings, "")

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        for flag in self.flags():
            flag.add_to(parser)

    def load(self, args: argparse.Namespace) -> C:
        try:
            return load_flags(self.settings, None, {}, self.flags(), args)
        except ConfigError as exc:
            if self.in_flags is None:
                raise
            raise ConfigError(self.in_flags(str(exc))) from None


def load_flags(
    cls: type[C], name: str | None, doc: Mapping[str, Any], flags: list[Flag], args: Any
) -> C:
    """Settings ``cls`` from table ``name`` of ``doc`` with these flags' values over it;
    an error about a value the command line gave names its flag."""
    given = given_from(flags, args)
    try:
        return load(cls, name, doc, given)
    except ConfigError as exc:
        raise ConfigError(as_flag(str(exc), flags, given)) from None


def as_flag(text: str, flags: list[Flag], given: Mapping[tuple[str, str], Any]) -> str:
    """An error about a setting the command line gave, naming its flag (``--device``)
    rather than its TOML key (``mav_ingest.device``): what the user typed; a check that
    names the flag itself (``sim_uav.laps (--laps): ...``) names it once. A tool's
    argument is named as its usage line shows it, when it has a metavar (``KEY``)."""
    for flag in flags:
        for table_name, field in flag.targets:
            prefix = f"{table_name}.{field}" if table_name else field
            itself = f" ({flag.option})"
            named = text.startswith((f"{prefix}:", f"{prefix}[", f"{prefix}{itself}:"))
            if not (named and (table_name, field) in given):
                continue
            if not flag.positional:
                return flag.option + text[len(prefix) :].removeprefix(itself)
            if isinstance(flag.metavar, str) and not table_name:
                return flag.metavar + text[len(prefix) :]
    return text


def tables_of(cls: type, name: str | None) -> set[str]:
    """The top-level TOML tables settings ``cls`` read: its own, its shared ones and
    its parts'."""
    hints = typing.get_type_hints(cls)
    out = {name} if name else set()
    for f in dataclasses.fields(cls):
        if _TABLE in f.metadata:
            out |= tables_of(hints[f.name], f.metadata[_TABLE])
    return out


def composite_keys(
    parts: tuple[ServiceSpec[Any], ...],
) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """What services run in one process publish, and subscribe to from outside: a key
    one of them publishes reaches the others by direct call."""
    publishes = tuple(dict.fromkeys(k for p in parts for k in p.publishes))
    subscribes = tuple(dict.fromkeys(k for p in parts for k in p.subscribes if k not in publishes))
    return publishes, subscribes

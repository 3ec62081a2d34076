"""What a recording says of where it came from: its metadata records, every one kept
in file order (a reader that keeps one a name lost a restarted service's settings).

- the run record ``liveris``: the recorder's (namespace, versions, host, ``started_ns``)
  or the import's (its sources, the clock offsets and how the flight controller's was
  found, the damage read past: ``import_record``);
- each service's settings, ``liveris.settings.<service>``: one record per service, node
  and settings, each with the ``zenoh_id`` of the node that answered; a restart (a new
  zenoh id), other settings, or a second node under the name adds one (the recorder
  keeps up to 8). Eval, the demo and the Foxglove drawing read one a service, the first
  (``Provenance.used``): the settings the flight began with; where there are more,
  their notes say so;
- a conflict, ``liveris.conflict.<service>``: more than one node answered for the
  service at once (``nodes``, the first ``zenoh_ids`` and their ``hosts``, as JSON
  lists): a forger, another rig on the namespace, a copy never stopped. Nothing tells
  which one flew; the notes say so (``Conflict``), and which record is read;
- any other record (``liveris.foxglove``, a user's), kept as it is.
"""

from __future__ import annotations

import datetime
import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from liveris.kernel.mcap_io import CONFLICT_RECORD, RUN_RECORD, SETTINGS_RECORD
from liveris.kernel.ris import CARRIER_RANGE_HZ, DEFAULT_CARRIER_HZ, RisGeometry, RisSettings
from services.predictor.core import PredictorConfig

ZENOH_ID = "zenoh_id"  # in a settings record: the node that answered
# The import's sources, keys of its run record (the files, "" for one not given).
IMPORT_SOURCES = ("bin", "mcs", "vna", "ris_log")
# The services whose settings hold the flight's [ris] table, whose word counts first.
RIS_SERVICES = ("optimizer", "sim-vna", "ris-driver")
# What the run facts take from the services' settings: the first that has a value wins.
FACTS = (
    ("scenario", RIS_SERVICES, "settings.ris.scenario"),
    ("carrier_hz", RIS_SERVICES, "settings.ris.carrier_hz"),
    ("solver", ("optimizer",), "settings.ris.solver"),
    ("t_pred_s", ("predictor",), "settings.t_pred_s"),
)


@dataclass(frozen=True, slots=True)
class SettingsRecord:
    """One ``liveris.settings.<service>`` record."""

    service: str
    values: Mapping[str, str]  # as recorded: the flattened settings, zenoh_id among them
    zenoh_id: str  # "" where the record names no node


@dataclass(frozen=True, slots=True)
class Conflict:
    """One ``liveris.conflict.<service>`` record: nodes that answered for one service
    at once."""

    service: str
    nodes: int  # how many answered (the ids name the first few)
    zenoh_ids: tuple[str, ...]
    hosts: tuple[str, ...]  # each id's, "" where its answer said none

    @classmethod
    def of(cls, service: str, values: Mapping[str, str]) -> Conflict:
        """From the record, read leniently: a field that is not what the recorder
        writes is left empty, the conflict stays."""

        def strings(key: str) -> tuple[str, ...]:
            try:
                got = json.loads(values.get(key, "[]"))
            except (ValueError, RecursionError):
                return ()
            ok = isinstance(got, list) and all(isinstance(x, str) for x in got)
            return tuple(got) if ok else ()

        ids, hosts = strings("zenoh_ids"), strings("hosts")
        try:
            nodes = int(values.get("nodes", ""))
        except ValueError:
            nodes = len(ids)
        return cls(service, max(nodes, len(ids), 2), ids, hosts)

    def describe(self) -> str:
        """The nodes, for a person: "2 nodes answered for the predictor at once (zenoh
        id a1, host pi; zenoh id b2, host forger)"."""
        ids = self.zenoh_ids
        hosts = self.hosts if len(self.hosts) == len(ids) else ("",) * len(ids)
        who = [f"zenoh id {z or '?'}, host {h or '?'}" for z, h in zip(ids, hosts, strict=True)]
        if who and self.nodes > len(ids):
            who.append(f"{self.nodes - len(ids)} more")
        named = f" ({'; '.join(who)})" if who else ""
        return f"{self.nodes} nodes answered for the {self.service} at once{named}"


@dataclass(frozen=True)
class Provenance:
    """A recording's metadata records, (name, values) in file order."""

    records: tuple[tuple[str, Mapping[str, str]], ...] = ()

    @classmethod
    def of(cls, metadata: Metadata) -> Provenance:
        """From the records in file order, or by name (one a name: a test's, a caller's
        that read them so)."""
        if isinstance(metadata, Provenance):
            return metadata
        pairs = metadata.items() if isinstance(metadata, Mapping) else metadata
        return cls(tuple((name, dict(values)) for name, values in pairs))

    @property
    def run(self) -> dict[str, str]:
        """The run record (the first), {} where there is none."""
        return dict(self.by_name().get(RUN_RECORD, {}))

    def by_name(self) -> dict[str, Mapping[str, str]]:
        """The first record of each name."""
        out: dict[str, Mapping[str, str]] = {}
        for name, values in self.records:
            out.setdefault(name, values)
        return out

    def settings(self, service: str) -> tuple[SettingsRecord, ...]:
        """Every settings record of ``service``, in the order recorded."""
        return tuple(
            SettingsRecord(service, values, values.get(ZENOH_ID, ""))
            for name, values in self.records
            if name == SETTINGS_RECORD + service
        )

    def used(self, service: str) -> SettingsRecord | None:
        """The record of ``service`` that is read: the first, the settings the flight
        began with."""
        found = self.settings(service)
        return found[0] if found else None

    def conflict(self, service: str) -> Conflict | None:
        """The conflict recorded for ``service`` (its first record), None where none."""
        for name, values in self.records:
            if name == CONFLICT_RECORD + service:
                return Conflict.of(service, values)
        return None

    def conflicts(self) -> list[Conflict]:
        """Every service's conflict, in the order recorded."""
        services = dict.fromkeys(
            name.removeprefix(CONFLICT_RECORD)
            for name, _ in self.records
            if name.startswith(CONFLICT_RECORD)
        )
        return [c for s in services if (c := self.conflict(s)) is not None]

    def note(self, service: str) -> str:
        """One line where ``service`` has a conflict or more than one settings record,
        saying which is read; "" where it has one record or none, and no conflict."""
        found = self.settings(service)
        conflict = self.conflict(service)
        if conflict is not None:
            if not found:
                read = "no record of its settings"
            else:
                first = found[0]
                host = first.values.get("host", "?")
                of = f"of its {len(found)} settings records " if len(found) > 1 else ""
                read = f"{of}the first is read (zenoh id {first.zenoh_id or '?'}, host {host})"
            return (
                f"conflict: {conflict.describe()}: any of them may be forged, nothing "
                f"tells which flew (docs/security.md); {read}"
            )
        if len(found) < 2:
            return ""
        ids = ", ".join(r.zenoh_id or "?" for r in found)
        return (
            f"{len(found)} records of the {service}'s settings (zenoh ids {ids}: it "
            "restarted, or another node answered under its name): the first is read"
        )

    def notes(self) -> list[str]:
        """``note`` of every service with a conflict or more than one settings record."""
        services = dict.fromkeys(
            name.removeprefix(prefix)
            for name, _ in self.records
            for prefix in (SETTINGS_RECORD, CONFLICT_RECORD)
            if name.startswith(prefix)
        )
        return [n for s in services if (n := self.note(s))]


Metadata = Provenance | Mapping[str, Mapping[str, str]] | Iterable[tuple[str, Mapping[str, str]]]


def ris_settings_of(metadata: Metadata) -> tuple[RisSettings, str]:
    """The [ris] table the flight was flown with, from the optimizer's (else the
    simulated VNA's, the driver's) settings record; else the defaults, and a note
    saying so: the tracking loss is computed for the scenario's antennas."""
    prov = Provenance.of(metadata)
    for service in RIS_SERVICES:
        used = prov.used(service)
        if used is None or not used.values:
            continue
        several = prov.note(service)
        ris = {
            k.removeprefix("settings.ris."): v
            for k, v in used.values.items()
            if k.startswith("settings.ris.")
        }
        try:

            def value(key: str, ris: dict[str, str] = ris) -> Any:
                try:
                    return json.loads(ris[key])
                except ValueError:
                    return ris[key]  # a string is recorded as it is

            geometry = {
                k.removeprefix("geometry."): value(k) for k in ris if k.startswith("geometry.")
            }
            if "lever_arm_frd_m" in geometry:
                geometry["lever_arm_frd_m"] = tuple(geometry["lever_arm_frd_m"])
            kw: dict[str, Any] = {
                k: value(k)
                for k in ("scenario", "carrier_hz", "solver", "static_yaw_nwu_rad")
                if k in ris
            }
            for k in ("tx_nwu_m", "rx_nwu_m"):
                if ris.get(k) not in (None, "null"):
                    kw[k] = tuple(value(k))
            return RisSettings(geometry=RisGeometry(**geometry), **kw), several
        except (KeyError, TypeError, ValueError, AttributeError, RecursionError) as exc:
            reason = "nested too deep" if isinstance(exc, RecursionError) else str(exc)[:80]
            note = f"the recording's [ris] settings unreadable ({reason}): defaults"
            return RisSettings(), "; ".join(filter(None, [note, several]))
    return RisSettings(), "no [ris] settings in the recording: the defaults (scenario ii)"


def predictor_config_of(metadata: Metadata, t_pred_s: float) -> tuple[PredictorConfig, str]:
    """The predictor's settings the flight was flown with (its settings record: the
    lever arm and the part-age bound), at eval's t_pred; else the defaults, and a note.
    A flight with a 1 m lever arm read as 73 cm of prediction error on the defaults."""
    prov = Provenance.of(metadata)
    used = prov.used("predictor")
    if used is None or not used.values:
        return PredictorConfig(t_pred_s=t_pred_s), ""
    record, several = used.values, prov.note("predictor")
    kw: dict[str, Any] = {}
    try:
        if "settings.lever_arm_frd_m" in record:
            kw["lever_arm_frd_m"] = tuple(json.loads(record["settings.lever_arm_frd_m"]))
        if "settings.max_part_age_s" in record:
            kw["max_part_age_s"] = float(json.loads(record["settings.max_part_age_s"]))
        return PredictorConfig(t_pred_s=t_pred_s, **kw), several
    except (TypeError, ValueError, RecursionError) as exc:
        reason = "nested too deep" if isinstance(exc, RecursionError) else str(exc)[:80]
        note = f"predictor settings unreadable ({reason})"
        return PredictorConfig(t_pred_s=t_pred_s), "; ".join(filter(None, [note, several]))


def run_facts(metadata: Metadata) -> dict[str, str]:
    """The recording's run record with what the services' settings records add:
    the scenario, the carrier, the solver and t_pred the flight was flown with."""
    prov = Provenance.of(metadata)
    out = prov.run
    for fact, services, key in FACTS:
        for service in services:
            used = prov.used(service)
            value = used.values.get(key) if used is not None else None
            if value not in (None, "null") and fact not in out:
                out[fact] = value
    return out


def fc_alignment_of(metadata: Metadata) -> dict[str, str] | None:
    """How the recording's flight-controller clock was put on the motion capture's,
    when an import says so: the prediction errors rest on it."""
    run = Provenance.of(metadata).run
    found = {k: v for k, v in run.items() if k.startswith(("fc_alignment", "fc_clock"))}
    if "offset_fc_ms" in run:
        found["offset_fc_ms"] = run["offset_fc_ms"]
    return found or None


def import_record(
    sources: Mapping[str, str],
    offsets_ms: Mapping[str, float],
    fc_alignment: Mapping[str, str],
    warnings: list[str],
) -> dict[str, str]:
    """The run record of an import: its sources (IMPORT_SOURCES), each clock offset
    (``offset_<clock>_ms``), how the flight controller's was found (``fc_alignment``
    and its figures) and the damage read past (``import_warnings``)."""
    return {
        **sources,
        **{f"offset_{k}_ms": str(v) for k, v in offsets_ms.items()},
        **fc_alignment,
        **({"import_warnings": "; ".join(warnings)} if warnings else {}),
    }


def flight_detail(meta: Mapping[str, str]) -> str:
    """What the run facts say of the flight, in a few words."""
    parts = []
    if meta.get("scenario"):
        parts.append(f"scenario {meta['scenario']}")
    if meta.get("flight"):
        parts.append(f"{meta['flight']} flight")
    started = meta.get("started_ns", "")
    if started.isdigit():
        try:
            when = datetime.datetime.fromtimestamp(int(started) / 1e9, datetime.UTC)
            parts.append(f"recorded {when:%Y-%m-%d %H:%M} UTC")
        except (OverflowError, OSError, ValueError):  # a time no calendar holds
            pass
    sources = [Path(meta[k]).name for k in IMPORT_SOURCES if meta.get(k)]
    if sources:
        parts.append("imported from " + ", ".join(sources))
    return ", ".join(parts)


def carrier_of(meta: Mapping[str, str]) -> tuple[float, str]:
    """(carrier_hz, note): the run facts', else the default of [ris] carrier_hz."""
    try:
        hz = float(meta.get("carrier_hz", "nan"))
    except ValueError:
        hz = math.nan
    lo, hi = CARRIER_RANGE_HZ
    if math.isfinite(hz) and lo <= hz <= hi:
        return hz, ""
    return DEFAULT_CARRIER_HZ, "the default [ris] carrier_hz: not in the recording"

"""``liveris import``: a recording from what a lab has, read by one reader a format
(``liveris.analysis.sources``: ``--bin`` DataFlash, ``--mcs`` motion capture, ``--vna``
CSV or Touchstone, ``--ris-log`` the RIS controller's patterns) and written on one clock.

Clocks: the recording runs on the RIS log's clock when there is one, else on the
motion capture's, else on the flight controller's. The flight controller is aligned
to the motion capture by its gyro against the motion capture's attitude rates (or by
positions, ``--fc-align``), the VNA to the RIS log by the deliberate optimal/off
switching; offsets that no signal ties together are taken
from ``--mcs-offset-s`` / ``--vna-offset-s`` (default 0: the same clock).
"""

from __future__ import annotations

import heapq
import math
import re
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from liveris.analysis.alignment import FC_ALIGNMENTS, GIVEN, align_fc, align_vna
from liveris.analysis.provenance import IMPORT_SOURCES, import_record
from liveris.analysis.sources import SourceFormatError
from liveris.analysis.sources.dataflash_states import StateColumns, read_bin_log
from liveris.analysis.sources.mocap import read_mcs
from liveris.analysis.sources.ris_log import read_ris_log
from liveris.analysis.sources.vna import VnaSample, read_vna
from liveris.errors import RunError, UsageError
from liveris.kernel.config import MAX_SECONDS, exists
from liveris.kernel.declare import ToolSpec, flags_of, setting
from liveris.kernel.mcap_io import FlightWriter, create_new
from liveris.kernel.progress import PhaseProgress
from liveris.kernel.ris import MAX_ELEMENTS
from schemas.base import NS_PER_S as S
from schemas.base import TIME_MAX_NS, SchemaError
from schemas.messages import McsPose, RisApplied, RisLatched, VnaS21

# A word of an ImportSettings error that may be a field's name: any but one inside a
# quoted value (``got 'mcs'``).
_FIELD_WORD = re.compile(r"(?<![\w'\"-])[a-z][a-z0-9_]*(?![\w'\"])")


@dataclass(frozen=True, kw_only=True)
class ImportSettings:
    """What ``liveris import`` is given: its sources, their clocks, the file to write.
    Checked when made: a bad value is one line naming its field (``in_flags`` names
    the flags instead, for the command line)."""

    bin: str | None = setting(None, help="ArduPilot DataFlash log (XKF1/NKF1 and IMU)")
    mcs: str | None = setting(None, help="motion-capture CSV (Vicon Tracker or generic)")
    mcs_tracks: Literal["body", "ris"] = setting(
        "body", help="what the mocap tracked: the body origin (lever arm applied) or the RIS"
    )
    vna: tuple[str, ...] = setting((), help="VNA CSV, or Touchstone .s2p sweeps")
    vna_period_s: float = setting(0.02, help="sweep period for .s2p files without a time comment")
    ris_log: str | None = setting(None, help="the RIS controller's applied patterns (CSV t_s,hex)")
    ris_elements: int = setting(
        120, help="elements of the RIS in --ris-log: its patterns have one hex digit per 4"
    )
    mcs_offset_s: float = setting(0.0, help="mocap clock minus RIS-log clock, when both are given")
    vna_offset_s: float = setting(0.0, help="VNA clock offset when there is no RIS log to align on")
    fc_offset_s: float | None = setting(
        None,
        help="flight-controller clock offset (default: found from mocap, see --fc-align)",
    )
    fc_align: Literal["rates", "position"] = setting(
        "rates",
        help="how the flight controller's clock is found from mocap: the gyro against the "
        "mocap's attitude rates (unbiased), or positions (absorbs the EKF's lag)",
    )
    gyro_filter_hz: float | None = setting(
        None,
        help="the flight controller's gyro low-pass (default: the log's INS_GYRO_FILTER, "
        "else 20 Hz); applied to the mocap rates too, so the two have the same phase",
    )
    output: str = setting(short="-o", help="the MCAP file to write")

    def __post_init__(self) -> None:
        if isinstance(self.vna, str):
            raise ValueError("vna: a sequence of files, not one name")
        object.__setattr__(self, "vna", tuple(self.vna or ()))  # argparse gives a list
        if not any((self.bin, self.mcs, self.vna, self.ris_log)):
            raise ValueError("give at least one of bin, mcs, vna, ris_log")
        if self.mcs_tracks not in ("body", "ris"):
            raise ValueError(f"mcs_tracks: one of body, ris, got {self.mcs_tracks!r}")
        if self.fc_align not in FC_ALIGNMENTS:
            raise ValueError(f"fc_align: one of {', '.join(FC_ALIGNMENTS)}")
        for name in ("mcs_offset_s", "vna_offset_s", "fc_offset_s"):
            value = getattr(self, name)
            if value is not None and not abs(value) <= MAX_SECONDS:  # NaN too
                raise ValueError(f"{name}: at most {MAX_SECONDS:g} s either way, got {value:g}")
        for name in ("vna_period_s", "gyro_filter_hz"):
            value = getattr(self, name)
            if value is not None and not math.isfinite(value):
                raise ValueError(f"{name}: must be finite, got {value}")
        if not 1 <= self.ris_elements <= MAX_ELEMENTS:
            raise ValueError(
                f"ris_elements must be within 1..{MAX_ELEMENTS}, got {self.ris_elements}"
            )

    def sources(self) -> dict[str, str]:
        """The files read, as the recording's run record names them ("": not given)."""
        files = {
            "bin": self.bin,
            "mcs": self.mcs,
            "vna": " ".join(self.vna),
            "ris_log": self.ris_log,
        }
        return {k: files[k] or "" for k in IMPORT_SOURCES}


def in_flags(text: str) -> str:
    """An ImportSettings error in the command line's words: its fields named by their
    flags (``ris_elements must be ...`` is ``--ris-elements must be ...``); a value
    quoted in it is left as it is."""
    flags = {f.targets[0][1]: f.option for f in flags_of(ImportSettings, "")}
    return _FIELD_WORD.sub(lambda m: flags.get(m.group(), m.group()), text)


@dataclass
class Imported:
    states: StateColumns = field(default_factory=lambda: StateColumns.empty())
    mcs: list[McsPose] = field(default_factory=list)
    vna: list[VnaS21] = field(default_factory=list)
    latched: list[RisLatched] = field(default_factory=list)
    applied: list[RisApplied] = field(default_factory=list)
    offsets_ms: dict[str, float] = field(default_factory=dict)
    # How the flight controller's clock was put on the motion capture's (written as
    # metadata: eval warns when a prediction-error table rests on an automatic one).
    fc_alignment: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)  # damage read past, for stderr


# --- the clocks -------------------------------------------------------------------------
def _vna_message(v: VnaSample, offset_ns: int) -> VnaS21:
    try:
        return VnaS21(t_ns=v.t_ns + offset_ns, s21_db=v.s21_db)
    except SchemaError as exc:
        raise SourceFormatError(
            f"--vna: a sweep at {v.t_ns / S:.3f} s is at {(v.t_ns + offset_ns) / S:.3f} s after "
            f"the clock offset: {exc}"
        ) from None


def _shift(msgs: list[Any], offset_ns: int, *fields: str) -> list[Any]:
    out = []
    for m in msgs:
        d = m.to_dict()
        for f in fields:
            if d.get(f) is not None:
                d[f] += offset_ns
        out.append(type(m).from_dict(d))
    return out


def build(settings: ImportSettings, progress: PhaseProgress | None = None) -> Imported:
    """The sources read and put on one clock (the module's docstring); ``progress``
    draws the .bin's bytes scanned."""
    s = settings
    imp = Imported()
    if s.ris_log:
        imp.latched, imp.applied = read_ris_log(s.ris_log, s.ris_elements)
    if s.mcs:
        # On the RIS log's clock if there is one (offset given), else the mocap is master.
        mcs = read_mcs(s.mcs, s.mcs_tracks)
        imp.mcs = _shift(mcs, round(s.mcs_offset_s * S), "t_ns") if s.ris_log else mcs
        if s.ris_log:
            imp.offsets_ms["mcs"] = s.mcs_offset_s * 1e3
    if s.bin:
        update = progress.phase(f"read {Path(s.bin).name}") if progress else None
        log = read_bin_log(s.bin, update)
        if log.damage or log.left_out:
            parts = [log.damage.describe()] if log.damage else []
            parts += [f"left out {n} {why}" for why, n in log.left_out.items()]
            imp.warnings.append(f"{s.bin}: read past damage: {'; '.join(parts)}")
        if s.fc_offset_s is not None:
            off = round(s.fc_offset_s * S)
            imp.fc_alignment = {"fc_alignment": GIVEN}
        elif imp.mcs:
            off, imp.fc_alignment, warnings = align_fc(
                log, imp.mcs, s.fc_align, s.gyro_filter_hz, s.bin
            )
            imp.warnings += warnings
        else:
            off = 0
        imp.states = log.states.shifted(off)
        imp.offsets_ms["fc"] = (
            float(np.median(off)) / 1e6 if not isinstance(off, int) else off / 1e6
        )
    if s.vna:
        vna = read_vna(s.vna, period_s=s.vna_period_s)
        if imp.latched:
            off = align_vna(imp.latched, vna, s.vna_offset_s)
        else:
            off = round(s.vna_offset_s * S)
        imp.vna = [_vna_message(v, off) for v in vna]
        imp.offsets_ms["vna"] = off / 1e6
    return imp


def write(
    imp: Imported,
    out: str | Path,
    metadata: dict[str, str],
    progress: PhaseProgress | None = None,
) -> dict[str, int]:
    """The recording, into a new file (never over one: FileExistsError), its folder
    made if missing; a write that fails leaves no half file behind. Its run record is
    ``metadata`` (the sources: ImportSettings.sources) with what the import found
    (provenance.import_record)."""
    others = [
        ("mcs/pose", imp.mcs, "t_ns"),
        ("vna/s21", imp.vna, "t_ns"),
        ("ris/latched", imp.latched, "t_ns"),
        ("ris/applied", imp.applied, "t_applied_ns"),
    ]
    small = sorted(
        ((getattr(m, f), topic, m) for topic, msgs, f in others for m in msgs), key=lambda x: x[0]
    )
    t_states = imp.states.t_ref_ns
    order = np.argsort(t_states, kind="stable")
    ends = [(int(t_states[order[i]]), "uav/state") for i in (0, -1) if len(order)]
    ends += [(t, topic) for t, topic, _ in small[:1] + small[-1:]]
    for t, topic in ends:  # the clock offsets may have moved them
        if not 0 <= t <= TIME_MAX_NS:
            raise SourceFormatError(
                f"{topic}: at {t / S:.3f} s after the clock offsets, outside 0 to 2**62 ns"
            )

    def states() -> Iterator[tuple[int, str, Any]]:
        # one message at a time, in time order: never a list of them all
        for i in order.tolist():
            yield int(t_states[i]), "uav/state", i

    total = len(order) + len(small)
    with create_new(out) as fh:
        try:
            w = FlightWriter(
                fh,
                metadata=import_record(metadata, imp.offsets_ms, imp.fc_alignment, imp.warnings),
            )
            update = progress.phase(f"write {Path(out).name}") if progress else None
            merged = heapq.merge(states(), small, key=lambda x: x[0])  # stable: states first
            for n, (t, topic, m) in enumerate(merged):
                message = imp.states.message(m) if topic == "uav/state" else m
                w.add(topic, message.encode(), t)
                if update is not None and n % 4096 == 0:
                    update(n, total)
            w.finish()
            if update is not None:
                update(total, total)
        except BaseException:
            Path(out).unlink(missing_ok=True)  # created above: ours to remove
            raise
    counts = {"uav/state": len(imp.states)} if len(imp.states) else {}
    counts.update({topic: len(msgs) for topic, msgs, _ in others if msgs})
    return counts


# --- liveris import ---------------------------------------------------------------------
def import_flight(settings: ImportSettings) -> int:
    """``liveris import``: the sources read, put on one clock and written to a new
    recording; what the import found of the clocks printed."""
    output = settings.output
    if exists(output):  # before the sources are read: they may take a while
        raise UsageError(f"-o {output} exists: refusing to overwrite it")
    with PhaseProgress() as progress:  # wiped if an error ends the import
        try:
            imp = build(settings, progress)
        except SourceFormatError as exc:
            raise UsageError(str(exc)) from None
        try:
            counts = write(imp, output, settings.sources(), progress)
        except FileExistsError:
            raise UsageError(f"-o {output} exists: refusing to overwrite it") from None
        except OSError as exc:
            raise RunError(f"cannot write {output}: {exc}") from None
        progress.finish()
    for warning in imp.warnings:
        print(f"liveris import: warning: {warning}", file=sys.stderr)
    print(f"wrote {output}: " + ", ".join(f"{t} {n}" for t, n in counts.items()))
    for name, value in imp.offsets_ms.items():
        how = ""
        if name == "fc" and (a := imp.fc_alignment):
            how = f" (from {a['fc_alignment']}"
            if "fc_alignment_uncertainty_ms" in a:
                how += f", +/- {a['fc_alignment_uncertainty_ms']} ms"
            how += ")"
        print(f"  clock offset {name}: {value:+.3f} ms{how}")
    return 0


IMPORT = ToolSpec(
    verb="import",
    summary="a recording from lab data (.bin, mocap, VNA, RIS log)",
    description="A recording, as the recorder writes one, from what a lab has: an "
    "ArduPilot DataFlash log, motion capture, VNA sweeps and the RIS controller's "
    "patterns, put on one clock (docs/lab-data.md).",
    settings=ImportSettings,
    run=import_flight,
    in_flags=in_flags,
)

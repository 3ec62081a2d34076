"""ris/latched and ris/applied from the RIS controller's log of applied patterns: CSV
``t_s,hex`` (optional ``kind``, ``mode``; inferred from the patterns when absent,
docs/lab-data.md)."""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

from liveris.analysis.sources import SourceFormatError
from liveris.analysis.sources.rows import header_of, read_rows, row_time_ns
from schemas.base import NS_PER_S as S
from schemas.messages import RisApplied, RisLatched

HEX_PATTERN = re.compile(r"(?:0[xX])?([0-9A-F]+)")


def read_ris_log(
    path: str | Path, n_elements: int = 120
) -> tuple[list[RisLatched], list[RisApplied]]:
    """The board's patterns: upper-case hex of n_elements bits (the board's own replies,
    docs/ris-board.md, Protocol), times that never go backwards."""
    path = Path(path)
    rows = read_rows(path)
    header = header_of(rows, path)
    if "hex" not in header:
        raise SourceFormatError(f"{path}: header needs t_s (or t_ns) and hex")
    ih = header.index("hex")
    digits = -(-n_elements // 4)
    latched, applied = [], []
    t_last = -1
    for k, r in enumerate(rows[1:]):
        line, cells = r
        t = row_time_ns(header, r, path)
        if t < t_last:
            raise SourceFormatError(
                f"{path}:{line}: time goes backwards ({t / S:.6f} s after {t_last / S:.6f} s)"
            )
        t_last = t
        text = cells[ih].strip() if ih < len(cells) else ""
        m = HEX_PATTERN.fullmatch(text)
        if m is None or len(m.group(1)) != digits:
            raise SourceFormatError(
                f"{path}:{line}: not a pattern of {digits} upper-case hex digits: {text[:40]!r}"
            )
        hex_ = m.group(1)
        try:
            kind = cells[header.index("kind")].strip() if "kind" in header else None
            mode = cells[header.index("mode")].strip() if "mode" in header else None
            latched.append(RisLatched(t_ns=t, hex=hex_))
            applied.append(
                RisApplied(
                    seq=k,
                    hex=hex_,
                    t_sent_ns=t,
                    t_applied_ns=t,
                    rtt_ns=0,
                    source="config",
                    kind=kind or None,  # type: ignore[arg-type]
                    mode=mode or None,  # type: ignore[arg-type]
                )
            )
        except (IndexError, ValueError) as exc:  # a short row, an unknown kind or mode
            raise SourceFormatError(f"{path}:{line}: {exc}") from None
    if not latched:
        raise SourceFormatError(f"{path}: no patterns")
    if "kind" not in header or "mode" not in header:
        kinds = infer_kinds([a.t_applied_ns for a in applied], [a.hex for a in applied])
        applied = [
            RisApplied.from_dict({**a.to_dict(), "kind": a.kind or kind, "mode": a.mode or mode})
            for a, (kind, mode) in zip(applied, kinds, strict=True)
        ]
    return latched, applied


# The optimizer's alternation toggles optimum and off on every update (50 Hz, docs/
# channel-and-solver.md, Modes): toggles at most this far apart, ALT_MIN_TOGGLES in a
# row, are alternation. The paper's phases are 10 s of it.
ALT_MAX_STEP_NS = 100_000_000
ALT_MIN_TOGGLES = 3


def infer_kinds(t_ns: Sequence[int], hexes: Sequence[str]) -> list[tuple[str, str]]:
    """(kind, mode) of each pattern of a log that does not say (docs/lab-data.md,
    The RIS log): inside a run of optimum/off toggles, mode ``alternate`` and kind
    ``off`` for the all-zero pattern, ``optimal`` for the other; outside one, an
    all-zero pattern between two others is an optimum that is all zeros (``active``,
    ``optimal``), a run of them is the off mode; every other pattern is ``active``."""
    zero = [set(h) == {"0"} for h in hexes]
    n = len(zero)
    toggle = [
        zero[j] != zero[j + 1] and t_ns[j + 1] - t_ns[j] <= ALT_MAX_STEP_NS for j in range(n - 1)
    ]
    alternating = [False] * n
    j = 0
    while j < n - 1:
        if not toggle[j]:
            j += 1
            continue
        end = j
        while end < n - 1 and toggle[end]:
            end += 1
        if end - j >= ALT_MIN_TOGGLES:
            for i in range(j, end + 1):
                alternating[i] = True
        j = end
    out = []
    for i in range(n):
        if alternating[i]:
            out.append(("off" if zero[i] else "optimal", "alternate"))
        elif not zero[i]:
            out.append(("optimal", "active"))
        else:
            between = 0 < i < n - 1 and not zero[i - 1] and not zero[i + 1]
            out.append(("optimal", "active") if between else ("off", "off"))
    return out

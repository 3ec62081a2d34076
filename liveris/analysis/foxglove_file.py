"""``liveris eval FLIGHT.mcap --foxglove OUT.mcap``: a recording (or an imported flight)
with what ``liveris view`` draws beside its own topics, so that Foxglove shows it with
the layout it shows a live flight with (deploy/foxglove/liveris.json).

Here, not in the recorder: an imported flight never passed through a recorder; the
recorder on the Pi stays the short path that keeps the flight and nothing else; and
a recording is redrawn whenever the drawing improves, without ever being rewritten.
The drawing is the view's own painter (services/view/core.py), fed the recording's
messages in log-time order, so the two give the same picture. The status numbers are
the one thing a recording does not hold: they are asked of running services.
"""

from __future__ import annotations

import contextlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from liveris import __version__
from liveris.analysis.provenance import Provenance, ris_settings_of
from liveris.kernel.mcap_io import FlightWriter, Recorded, create_new, read_recording
from liveris.kernel.mcap_lenient import LOST_CHANNEL_PREFIX
from schemas import keys
from schemas.base import SchemaError
from schemas.messages import LogRecord
from services.view import core
from services.view.core import Drawn, Painter

METADATA_NAME = "liveris.foxglove"


@dataclass(frozen=True, slots=True)
class Drawing:
    path: Path
    copied: int  # the recording's own messages, as they were
    drawn: int  # what the painter added
    undrawn: int  # messages of a liveris topic that did not decode: copied, not drawn
    note: str  # where the [ris] settings came from, when not from the recording


def write_foxglove(src: Path, dst: Path, max_scene_hz: float = core.MAX_SCENE_HZ) -> Drawing:
    """Copy src into the new file dst (never an existing one) with the drawn channels
    added. The raw channels keep their payloads, log and publish times."""
    records: list[tuple[str, dict[str, str]]] = []
    messages, salvage = read_recording(src, metadata=records)
    provenance = Provenance.of(records)
    ris, note = ris_settings_of(provenance)
    painter = Painter(ris.geometry, ris.link(), ris.preset.ris_target_nwu_m, max_scene_hz)
    out = create_new(dst)
    try:
        copied, drawn, undrawn = _copy_and_draw(
            out, src, provenance, messages, painter, max_scene_hz
        )
        out.close()  # its last flush can fail too (a full disk)
    except BaseException:
        with contextlib.suppress(OSError):
            out.close()
        dst.unlink(missing_ok=True)  # ours, half-written: the recording itself is untouched
        raise
    notes = [note] if note else []
    if painter.refused:
        notes.append(
            f"{painter.refused} patterns not drawn: not of the {ris.geometry.n_elements} "
            f"elements of the RIS drawn (the flight's [ris] geometry is not recorded)"
        )
    if not salvage.intact:
        notes.append(f"the recording: {salvage.describe()}")
    return Drawing(dst, copied, drawn, undrawn, "; ".join(notes))


def _copy_and_draw(
    out: IO[bytes],
    src: Path,
    provenance: Provenance,
    messages: list[Recorded],
    painter: Painter,
    max_scene_hz: float,
) -> tuple[int, int, int]:
    writer = FlightWriter(out)
    for name, record in provenance.records:  # every one: a service's several too
        if name != METADATA_NAME:  # that of an earlier drawing: replaced by this one's
            writer.add_metadata(name, dict(record))
    facts = {
        "source": src.name,
        "liveris_version": __version__,
        "max_scene_hz": f"{max_scene_hz:g}",
    }
    writer.add_metadata(METADATA_NAME, facts)
    for topic in core.DRAWN:
        name, schema = core.schema_of(topic)
        writer.register(topic, name, json.dumps(schema).encode())
    copied = drawn = undrawn = 0

    def draw(items: list[Drawn]) -> int:
        for d in items:
            writer.add(d.topic, json.dumps(d.obj).encode(), d.t_ns)
        return len(items)

    last_ns = 0
    for m in messages:
        if m.topic in core.DRAWN or m.topic.startswith(core.STATUS_TOPIC_PREFIX + "/"):
            continue  # a file drawn before: drawn again, not twice
        writer.add(m.topic, m.payload, m.log_time_ns, m.publish_time_ns)
        copied += 1
        last_ns = max(last_ns, m.log_time_ns)
        # a channel whose record was lost (lost-channel/<id>) is copied, not drawn
        cls = None if m.topic.startswith(LOST_CHANNEL_PREFIX) else keys.message_of(m.topic)
        if cls is None:
            continue
        try:
            msg = cls.decode(m.payload)
        except SchemaError:
            undrawn += 1
            continue
        if isinstance(msg, LogRecord) and msg.service != keys.log_service(m.topic):
            undrawn += 1  # a line under another service's name (docs/security.md)
            continue
        drawn += draw(painter.take(msg, core.own_time_ns(msg) or m.log_time_ns))
    # what the throttle still held: the last pattern of the flight, at its due time
    drawn += draw(painter.flush(last_ns + round(1e9 / max_scene_hz)))
    writer.finish()
    return copied, drawn, undrawn

"""The one-shot tools that need no more than the kernel: ``liveris solve`` (the
optimizer's solvers on one pose), ``liveris schema`` (the messages' JSON Schemas) and
``liveris recover`` (a recording whose recorder was killed). Each is declared as a
service is (liveris.kernel.declare.ToolSpec): its settings from its flags, every value
checked before its run."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from liveris.errors import RunError, UsageError
from liveris.kernel.config import is_file, make_folder
from liveris.kernel.declare import ToolSpec, setting, table
from liveris.kernel.ris import RisSettings

# --- solve ----------------------------------------------------------------------------
Pose6 = tuple[float, float, float, float, float, float]


@dataclass(frozen=True, slots=True, kw_only=True)
class SolveSettings:
    ris: RisSettings = table("ris", RisSettings)
    ris_pose: Pose6 = setting(
        metavar=("X", "Y", "Z", "ROLL", "PITCH", "YAW"),
        help="RIS centre position NWU (m) and ZYX Euler attitude of FLU in NWU (rad)",
    )
    json: bool = setting(False, help="print one JSON object")


def solve(settings: SolveSettings) -> int:
    import numpy as np

    from liveris.kernel.ris import SOLVERS, ChannelModel, bits_to_str
    from schemas.messages import bits_to_hex

    ris = settings.ris
    scenario, geometry = ris.preset, ris.geometry
    x, y, z, roll, pitch, yaw = settings.ris_pose
    with np.errstate(all="ignore"):  # a pose 1e308 m away: said below, not warned
        h = ChannelModel(geometry, ris.link()).cascaded((x, y, z), (roll, pitch, yaw))
    if not np.isfinite(h).all() or not h.any():
        raise UsageError("--ris-pose: no channel at that pose (too far, or on an antenna)")
    sol = SOLVERS[ris.solver](h, geometry.amplitude_180)
    bits = bits_to_str(sol.bits)
    out = {
        "scenario": scenario.name,
        "solver": ris.solver,
        "bits": bits,
        "hex": bits_to_hex(bits),
        "h_eff_db": sol.h_eff_db,
        "c_rad": sol.c_rad,
        "h_eff_off_db": 20 * math.log10(abs(h.sum())),
        "n_elements": geometry.n_elements,
    }
    if settings.json:
        print(json.dumps(out, allow_nan=False))
    else:
        print(f"scenario ({scenario.name}) {scenario.title}, solver {ris.solver}")
        print(f"  pattern  !0x{out['hex']}")
        print(f"  |h_eff|  {sol.h_eff_db:.2f} dB   (off-state {out['h_eff_off_db']:.2f} dB)")
        print(f"  C        {sol.c_rad:.4f} rad")
    return 0


SOLVE = ToolSpec(
    verb="solve",
    summary="RIS pattern for one RIS pose in a scenario",
    description="The RIS pattern the optimizer would set for one RIS pose in a scenario "
    "(the [ris] settings' flags), with its effective channel |h_eff| against the "
    "all-off pattern's.",
    settings=SolveSettings,
    run=solve,
)


# --- schema ---------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class SchemaSettings:
    name: str | None = setting(
        None, positional=True, metavar="NAME", help="message type, e.g. UavState (default: all)"
    )
    out: str | None = setting(None, help="write NAME.schema.json files into this folder")

    def __post_init__(self) -> None:
        from schemas import ALL_MESSAGES

        known = [m.__name__ for m in ALL_MESSAGES]
        if self.name is not None and self.name not in known:
            raise ValueError(f"name: unknown message {self.name!r} (known: {', '.join(known)})")


def schema(settings: SchemaSettings) -> int:
    from schemas import ALL_MESSAGES

    by_name = {m.__name__: m for m in ALL_MESSAGES}
    names = list(by_name) if settings.name is None else [settings.name]
    if settings.out:
        out = make_folder(settings.out)
        for name in names:
            try:
                (out / f"{name}.schema.json").write_text(
                    json.dumps(by_name[name].json_schema(), indent=2) + "\n"
                )
            except OSError as exc:  # a folder of that name, a full disk
                raise RunError(f"cannot write {out / name}.schema.json: {exc.strerror}") from None
            print(out / f"{name}.schema.json")
    else:
        for name in names:
            print(json.dumps(by_name[name].json_schema(), indent=2))
    return 0


SCHEMA = ToolSpec(
    verb="schema",
    summary="print or write the JSON Schema of the messages",
    description="The JSON Schema of each message on the bus (schemas/messages.py): "
    "printed, or written as NAME.schema.json files.",
    settings=SchemaSettings,
    run=schema,
)


# --- recover --------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class RecoverSettings:
    file: str = setting(positional=True, help="the broken MCAP file")
    output: str = setting(short="-o", help="the repaired file to write")


def recover(settings: RecoverSettings) -> int:
    from liveris.kernel.mcap_io import recover as salvage_into
    from liveris.kernel.progress import ReadProgress

    src, dst = Path(settings.file), Path(settings.output)
    if not is_file(src):
        raise UsageError(f"no such file: {src}")
    bar = ReadProgress(src.name, "recover")
    try:
        salvage = salvage_into(src, dst, progress=bar)
    except FileExistsError:
        raise UsageError(f"-o {dst} exists: refusing to overwrite it") from None
    except OSError as exc:  # reading fails as RecordingError; this is the output
        raise RunError(f"cannot write {dst}: {exc}") from None
    finally:
        bar.clear()
    per_topic = ", ".join(f"{t} {n}" for t, n in sorted(salvage.topics.items()))
    print(f"recovered {salvage.messages} messages into {dst} ({per_topic})")
    for line in salvage.damage_lines():
        print(f"  skipped {line}")
    for cid, n in sorted(salvage.lost_channels.items()):
        print(f"  {n} messages of channel {cid}, whose Channel record was lost: lost-channel/{cid}")
    if not salvage.finished and salvage.cut_at is None:
        print("  the input was not finished (no footer, as a killed recorder leaves it)")
    return 0


RECOVER = ToolSpec(
    verb="recover",
    summary="salvage an MCAP file whose recorder was killed",
    description="Copy every record that checks out of a damaged or unfinished MCAP file "
    "(a recorder killed, a disk pulled) into a new, finished one; nothing is ever "
    "overwritten.",
    settings=RecoverSettings,
    run=recover,
)

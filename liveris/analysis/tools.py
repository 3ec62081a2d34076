"""The one-shot tools of the analysis: ``liveris propagate`` (the predictor's core on
one state) and ``liveris info`` (what a recording holds). Each is declared as a service
is (liveris.kernel.declare.ToolSpec): its settings from its flags, every value checked
before its run; the heavy imports wait for the run."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from liveris.errors import UsageError
from liveris.kernel.config import is_file
from liveris.kernel.declare import ToolSpec, setting, table
from services.predictor.core import PredictorConfig

# --- propagate ------------------------------------------------------------------------
# Far past any UavState (the schema refuses one over 4096 bytes), and a bounded read.
MAX_STATE_FILE_BYTES = 1 << 16


@dataclass(frozen=True, slots=True)
class PropagateSettings:
    state: str = setting(help="UavState JSON file")
    predictor: PredictorConfig = table("predictor", PredictorConfig, flags=("t_pred_s", "method"))
    json: bool = setting(False, help="print the RisPose JSON")

    def __post_init__(self) -> None:
        if self.predictor.auto:
            raise ValueError(
                "predictor.t_pred_s: auto needs a driver's measured delays: give seconds"
            )


def propagate(settings: PropagateSettings) -> int:
    from schemas import SchemaError, UavState
    from services.predictor.core import propagate as propagated

    config = settings.predictor
    try:
        with open(settings.state, "rb") as f:  # no more than a state can be: not /dev/zero
            payload = f.read(MAX_STATE_FILE_BYTES + 1)
    except OSError as exc:
        raise UsageError(f"cannot read --state {settings.state}: {exc.strerror}") from None
    try:
        state = UavState.decode(payload)
    except SchemaError as exc:
        raise UsageError(f"{settings.state}: {exc}") from None
    except RecursionError:  # until Message.decode turns deep nesting into SchemaError
        raise UsageError(f"{settings.state}: UavState: nested too deep") from None
    t_pred_s = config.fixed_t_pred_s
    pose = propagated(state, t_pred_s, config.method)
    if settings.json:
        print(pose.encode().decode())
    else:
        print(f"RIS pose at t + {t_pred_s * 1e3:.1f} ms ({config.method}), seq {pose.seq}")
        print("  position NWU  [{:.4f}, {:.4f}, {:.4f}] m".format(*pose.position_nwu_m))
        print("  attitude NWU  [{:.5f}, {:.5f}, {:.5f}] rad".format(*pose.attitude_nwu_rad))
        print("  position NED  [{:.4f}, {:.4f}, {:.4f}] m".format(*pose.position_ned_m))
        print("  attitude NED  [{:.5f}, {:.5f}, {:.5f}] rad".format(*pose.attitude_ned_rad))
    return 0


PROPAGATE = ToolSpec(
    verb="propagate",
    summary="predicted RIS pose for one UavState JSON file",
    description="The RIS pose the predictor would publish for one UavState (a JSON "
    "file, as on uav/state): the state propagated --t-pred seconds ahead and the lever "
    "arm applied (docs/frames.md).",
    settings=PropagateSettings,
    run=propagate,
)


# --- info -----------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class InfoSettings:
    file: str = setting(
        positional=True, metavar="FLIGHT.mcap", help="a recording (a damaged one too)"
    )
    json: bool = setting(False, help="print one JSON object")
    settings: bool = setting(
        False, help="also every service's settings records (--json always has them)"
    )


def info(settings: InfoSettings) -> int:
    from liveris.analysis.info import describe, recording_info
    from liveris.kernel.progress import ReadProgress

    path = Path(settings.file)
    if not is_file(path):
        raise UsageError(f"no such file: {path}")
    bar = ReadProgress(path.name)
    try:
        found = recording_info(path, progress=bar)
    finally:
        bar.clear()
    if settings.json:
        print(json.dumps(found.to_dict(), allow_nan=False))
    else:
        print("\n".join(describe(found, settings=settings.settings)))
    return 0


INFO = ToolSpec(
    verb="info",
    summary="what a recording holds: topics, rates, gaps, metadata",
    description="What a recording holds, like mcap info: its span, per topic the count, "
    "schema, median rate and largest gaps, the chunks' compression, the metadata, and "
    "what had to be skipped in a damaged file.",
    settings=InfoSettings,
    run=info,
)

"""Key expressions of the bus, in one place, and the message type each one carries."""

from __future__ import annotations

from schemas.base import Message
from schemas.messages import (
    LogRecord,
    McsPose,
    RisApplied,
    RisConfig,
    RisLatched,
    RisPose,
    UavState,
    VnaS21,
)

UAV_STATE = "uav/state"
RIS_POSE_PRED = "ris/pose_pred"
RIS_CONFIG = "ris/config"
RIS_APPLIED = "ris/applied"
RIS_MODE = "ris/mode"
RIS_LATCHED = "ris/latched"
MCS_POSE = "mcs/pose"
VNA_S21 = "vna/s21"
SIM_PHASE = "sim/phase"  # the simulated flight's phase, on every change
ALIVE_PREFIX = "liveris/alive"
STATUS_PREFIX = "liveris/status"
# The names liveris's own services answer under (liveris/alive/<name>,
# liveris/status/<name>): every verb of liveris/apps/registry.py. The recorder keeps
# room for each, which names made up by another node cannot take (docs/security.md).
SERVICE_NAMES = frozenset(
    {
        "mav-ingest",
        "predictor",
        "optimizer",
        "ris-driver",
        "recorder",
        "view",
        "replay",
        "chain",
        "predict-optimize",
        "sim-uav",
        "sim-ris",
        "sim-vna",
    }
)
# Each service's warnings and errors, one key per service: liveris/log/<service>.
LOG_PREFIX = "liveris/log"

# Topic -> message type, for the recorder's schema records and for decoding.
MESSAGE_OF_KEY: dict[str, type[Message]] = {
    UAV_STATE: UavState,
    RIS_POSE_PRED: RisPose,
    RIS_CONFIG: RisConfig,
    RIS_APPLIED: RisApplied,
    RIS_LATCHED: RisLatched,
    MCS_POSE: McsPose,
    VNA_S21: VnaS21,
}

# Keys that an operator puts by hand (no service publishes them).
OPERATOR_INPUTS = frozenset({RIS_MODE})

# Keys that carry events, not a periodic stream: a silence on them is no gap (liveris
# info). Every service's log, liveris/log/<service>, is one too (is_event).
EVENT_KEYS = frozenset({RIS_MODE, SIM_PHASE})


def log_key(service: str) -> str:
    return f"{LOG_PREFIX}/{service}"


def log_service(topic: str) -> str | None:
    """The service whose log a topic is (liveris/log/<service>), if it is one."""
    head, sep, name = topic.rpartition("/")
    return name if sep and head == LOG_PREFIX and name else None


def is_event(topic: str) -> bool:
    """Whether a topic (a key without the namespace) of ours carries events: a mode
    put, a phase begun, a line logged, each when it happens."""
    return topic in EVENT_KEYS or log_service(topic) is not None


def message_of(topic: str) -> type[Message] | None:
    """The message type a topic (a key without the namespace) carries, if it is ours."""
    cls = MESSAGE_OF_KEY.get(topic)
    if cls is None and log_service(topic) is not None:
        return LogRecord
    return cls

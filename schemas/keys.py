"""Key expressions of the bus, in one place, and the message type each one carries."""

from __future__ import annotations

from schemas.base import Message
from schemas.messages import (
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
ALIVE_PREFIX = "liveris/alive"
STATUS_PREFIX = "liveris/status"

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

# Who publishes and who subscribes what, per service verb: the compose check wires
# these up (every subscribed key needs a publisher, or is an operator's input).
TOPOLOGY: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "mav-ingest": ((UAV_STATE,), ()),
    "predictor": ((RIS_POSE_PRED,), (UAV_STATE,)),
    "optimizer": ((RIS_CONFIG,), (RIS_POSE_PRED, RIS_MODE)),
    "predict-optimize": ((RIS_POSE_PRED, RIS_CONFIG), (UAV_STATE, RIS_MODE)),
    "ris-driver": ((RIS_APPLIED,), (RIS_CONFIG,)),
    "chain": ((UAV_STATE, RIS_POSE_PRED, RIS_CONFIG, RIS_APPLIED), (RIS_MODE,)),
    "recorder": ((), ()),  # everything there is, nothing it needs
}
OPERATOR_INPUTS = frozenset({RIS_MODE})

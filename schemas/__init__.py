"""Message definitions: one source of truth for encoding, validation and JSON Schema."""

from schemas.base import ENCODING_JSON, SCHEMA_ENCODING, Message, SchemaError, Vec3
from schemas.messages import (
    ALL_MESSAGES,
    McsPose,
    RisApplied,
    RisConfig,
    RisLatched,
    RisPose,
    UavState,
    VnaS21,
    bits_to_hex,
    hex_to_bits,
)

__all__ = [
    "ALL_MESSAGES",
    "ENCODING_JSON",
    "SCHEMA_ENCODING",
    "McsPose",
    "Message",
    "RisApplied",
    "RisConfig",
    "RisLatched",
    "RisPose",
    "SchemaError",
    "UavState",
    "Vec3",
    "VnaS21",
    "bits_to_hex",
    "hex_to_bits",
]

"""Message definitions: one source of truth for encoding, validation and JSON Schema."""

from schemas.base import ENCODING_JSON, SCHEMA_ENCODING, Message, SchemaError, Vec3
from schemas.messages import (
    ALL_MESSAGES,
    RisApplied,
    RisConfig,
    RisPose,
    UavState,
    bits_to_hex,
    hex_to_bits,
)

__all__ = [
    "ALL_MESSAGES",
    "ENCODING_JSON",
    "SCHEMA_ENCODING",
    "Message",
    "RisApplied",
    "RisConfig",
    "RisPose",
    "SchemaError",
    "UavState",
    "Vec3",
    "bits_to_hex",
    "hex_to_bits",
]

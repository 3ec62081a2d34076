"""Foxglove's own definitions of its well-known schemas, to check what we write against.

foxglove-sdk ships each schema as the protobuf FileDescriptorSet its channels advertise
(``foxglove.messages.<Name>.get_schema()``). Read with protobuf's own descriptor pool
and JSON parser, they judge a JSON message independently of our hand-written JSON
Schemas: every field must exist in Foxglove's definition, with its type (protobuf's
JSON parser refuses an unknown field, a string for a number, a float for an int).

Foxglove's JSON encoding differs from protobuf's canonical JSON mapping in one place:
a time or duration is ``{"sec", "nsec"}``, where protobuf wants an RFC 3339 string or
"1.5s". Those are turned over first, checked for range on the way.
"""

from __future__ import annotations

import datetime
from functools import cache
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory
from google.protobuf.descriptor import Descriptor, FieldDescriptor

NSEC_PER_SEC = 1_000_000_000


@cache
def message_class(schema_name: str) -> Any:
    """The protobuf class of a Foxglove schema ("foxglove.FrameTransforms")."""
    import foxglove.messages

    short = schema_name.removeprefix("foxglove.")
    schema = getattr(foxglove.messages, short).get_schema()
    assert (schema.name, schema.encoding) == (schema_name, "protobuf"), schema.name
    files = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    for f in files.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


def _time_text(value: Any, duration: bool, where: str) -> str:
    if not (isinstance(value, dict) and value.keys() == {"sec", "nsec"}):
        raise ValueError(f"{where}: a time is {{sec, nsec}}, got {value!r}")
    sec, nsec = value["sec"], value["nsec"]
    if not all(type(v) is int for v in (sec, nsec)) or not 0 <= nsec < NSEC_PER_SEC:
        raise ValueError(f"{where}: sec and nsec are integers, 0 <= nsec < 1e9: {value!r}")
    if duration:
        return f"{sec}.{nsec:09d}s"
    if sec < 0:
        raise ValueError(f"{where}: a timestamp before 1970: {value!r}")
    t = datetime.datetime.fromtimestamp(sec, datetime.UTC)
    return t.strftime("%Y-%m-%dT%H:%M:%S") + f".{nsec:09d}Z"


def _repeated(field: FieldDescriptor) -> bool:
    is_repeated = getattr(field, "is_repeated", None)  # protobuf 6+; label went in 7
    if is_repeated is not None:
        return bool(is_repeated)
    return field.label == FieldDescriptor.LABEL_REPEATED


def _convert(value: Any, field: FieldDescriptor, where: str) -> Any:
    name = field.message_type.full_name
    if name in ("google.protobuf.Timestamp", "google.protobuf.Duration"):
        return _time_text(value, name.endswith("Duration"), where)
    return _protobuf_json(value, field.message_type, where)


def _protobuf_json(obj: Any, desc: Descriptor, where: str) -> Any:
    if not isinstance(obj, dict):
        return obj  # protobuf's parser says what is wrong with it
    out = {}
    for key, value in obj.items():
        field = desc.fields_by_name.get(key) or desc.fields_by_camelcase_name.get(key)
        if field is None or field.message_type is None:
            out[key] = value  # unknown (refused by the parser) or a scalar
            continue
        here = f"{where}.{key}"
        if _repeated(field) and isinstance(value, list):
            out[key] = [_convert(v, field, f"{here}[{i}]") for i, v in enumerate(value)]
        else:
            out[key] = _convert(value, field, here)
    return out


def check(schema_name: str, obj: dict[str, Any]) -> None:
    """Raise (ValueError, or protobuf's ParseError) unless obj is a valid message of
    the Foxglove schema in Foxglove's JSON encoding."""
    cls = message_class(schema_name)
    json_format.ParseDict(_protobuf_json(obj, cls.DESCRIPTOR, schema_name), cls())

"""The run log's format (``docs/log-format.md``): its channels, their JSON schemas built from the
per-step field table (`deltasim.record.FIELDS`), the metadata records, and the JSON encoding
the writer and the reader share.

References
----------
MCAP format specification, https://mcap.dev/spec
"""

from __future__ import annotations

import struct
from collections.abc import Mapping
from typing import Any

import numpy as np
import orjson
from mcap.opcode import Opcode

from deltasim.outputs import MCAP_MAGIC as MCAP_MAGIC  # the first bytes of an MCAP file; outputs recognises a log by them
from deltasim.record import (
    FIELDS_BY_TOPIC,
    TOPIC_DESCRIPTIONS,
    Field,
)

try:  # zstd is the default; the `mcap` package reads it only with `zstandard` installed
    import zstandard
except ImportError:  # pragma: no cover - exercised only on machines without zstandard
    zstandard = None  # type: ignore[assignment]
try:
    import lz4.frame as lz4_frame
except ImportError:  # pragma: no cover
    lz4_frame = None


METADATA_TOPIC = "/metadata"


EVENTS_TOPIC = "/events"


METADATA_NAME = "deltasim"


STATUS_NAME = "deltasim.status"


NS_PER_S = 1_000_000_000


def _field_schema(f: Field) -> dict:
    # "null" because JSON has no NaN/Infinity: a non-finite value is written as null
    # (orjson's behaviour) and read back as NaN.
    number = {"type": ["number", "null"]}
    if f.shape == ():
        return {**number, "description": f.description}
    schema: dict = number
    for size in reversed(f.shape):
        schema = {"type": "array", "items": schema, "minItems": size, "maxItems": size}
    return {**schema, "description": f.description}


def _topic_schema(topic: str) -> tuple[str, dict]:
    title, description = TOPIC_DESCRIPTIONS[topic]
    properties = {f.key: _field_schema(f) for f in FIELDS_BY_TOPIC[topic]}
    return title, {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        "type": "object",
        "properties": properties,
        "required": list(properties),
    }


CHANNEL_SCHEMAS: dict[str, tuple[str, dict]] = {
    **{topic: _topic_schema(topic) for topic in TOPIC_DESCRIPTIONS},
    METADATA_TOPIC: (
        "deltasim.Metadata",
        {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": "deltasim.Metadata",
            "description": "Free-form description of the run (geometry, gains, scenario, seed, versions).",
            "type": "object",
        },
    ),
    EVENTS_TOPIC: (
        "deltasim.Event",
        {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": "deltasim.Event",
            "description": "Something that happened during the run, at the message's time (e.g. a joint reaching its mechanical stop).",
            "type": "object",
            "properties": {
                "kind": {"type": "string", "description": "what happened: mechanical_stop"},
                "message": {"type": "string", "description": "one line saying it"},
                "joint": {"type": "string", "description": "the MuJoCo joint concerned, if any"},
            },
            "required": ["kind", "message"],
        },
    ),
}


REQUIRED_TOPICS = tuple(TOPIC_DESCRIPTIONS)


MESSAGE_FIXED_LEN = 2 + 4 + 8 + 8


MESSAGE_OPCODE = int(Opcode.MESSAGE)


RECORD_PREFIX = struct.Struct("<BQ")


JSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY


COMPRESSIONS = ("zstd", "lz4", "none")


KNOWN_OPCODES = {int(op) for op in Opcode}


def json_default(obj: Any) -> Any:
    # orjson serialises C-contiguous float arrays natively; views (e.g. a column slice) and
    # numpy scalars of other kinds come here.
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def dumps_json(obj: Any) -> bytes:
    return orjson.dumps(obj, default=json_default, option=JSON_OPTIONS)


def encode_metadata_record(values: Mapping[str, Any]) -> dict[str, str]:
    # MCAP metadata records are str -> str maps; every value is stored as JSON text so nested
    # objects survive and one rule (json.loads each value) decodes them all.
    return {str(key): dumps_json(value).decode() for key, value in values.items()}


def decode_metadata_record(values: Mapping[str, str]) -> dict[str, Any]:
    out = {}
    for key, text in values.items():
        try:
            out[key] = orjson.loads(text)
        except orjson.JSONDecodeError:
            out[key] = text  # written by another tool: keep the raw string
    return out

"""MCAP run logs: one message per control step on `/reference`, `/state` and `/control`.

A run log is an MCAP file (https://mcap.dev) with JSON messages on JSON-schema channels, so any
MCAP tool (the `mcap` CLI, Foxglove, the `mcap` Python package) can open it. The format, the
units and the frames are described in ``docs/log-format.md``; this package owns them, one room
each:

- `deltasim.logs.format`: the channels, their schemas (from the field table
  `deltasim.record.FIELDS`), the metadata records and the JSON encoding;
- `deltasim.logs.writer`: `RunLogWriter`, on the 1 kHz loop's critical path;
- `deltasim.logs.reader`: `read_run` and friends, streaming and bounded.

The names below are importable from `deltasim.logs`.

References
----------
MCAP format specification, https://mcap.dev/spec
"""

from deltasim.logs.format import CHANNEL_SCHEMAS, EVENTS_TOPIC, METADATA_NAME, METADATA_TOPIC, STATUS_NAME
from deltasim.logs.reader import (
    MAX_RECORD_BYTES,
    LogSummary,
    RunLog,
    fold_steps,
    list_channels,
    read_channel,
    read_log_summary,
    read_metadata,
    read_run,
)
from deltasim.logs.writer import RunLogWriter
from deltasim.record import CONTROL_TOPIC, REFERENCE_TOPIC, STATE_TOPIC

__all__ = [
    "CHANNEL_SCHEMAS",
    "CONTROL_TOPIC",
    "EVENTS_TOPIC",
    "MAX_RECORD_BYTES",
    "METADATA_NAME",
    "METADATA_TOPIC",
    "REFERENCE_TOPIC",
    "STATE_TOPIC",
    "STATUS_NAME",
    "LogSummary",
    "RunLog",
    "RunLogWriter",
    "fold_steps",
    "list_channels",
    "read_channel",
    "read_log_summary",
    "read_metadata",
    "read_run",
]

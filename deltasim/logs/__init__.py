"""MCAP run logs: one message per control step on `/reference`, `/state` and `/control`.

A run log is an MCAP file (https://mcap.dev) with JSON messages on JSON-schema channels, so any
MCAP tool (the `mcap` CLI, Foxglove, the `mcap` Python package) can open it. The format, the
units and the frames are described in ``docs/log-format.md``; this package owns them, one room
each:

- `deltasim.logs.format`: the channels, their schemas (from the field table
  `deltasim.record.FIELDS`), the metadata records and the JSON encoding;
- `deltasim.logs.writer`: `RunLogWriter`, on the 1 kHz loop's critical path;
- `deltasim.logs.reader`: `read_run` and friends, streaming and bounded.

The names listed below are importable from `deltasim.logs`, each room imported when first needed
(`deltasim.lazy`).

References
----------
MCAP format specification, https://mcap.dev/spec
"""

from deltasim.lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(__name__, {
    "format": ("CHANNEL_SCHEMAS", "EVENTS_TOPIC", "METADATA_NAME", "METADATA_TOPIC", "STATUS_NAME"),
    "reader": ("MAX_RECORD_BYTES", "LogSummary", "RunLog", "fold_steps", "list_channels", "read_channel", "read_log_summary",
               "read_metadata", "read_run"),
    "writer": ("RunLogWriter",),
    "deltasim.record": ("CONTROL_TOPIC", "REFERENCE_TOPIC", "STATE_TOPIC"),
})

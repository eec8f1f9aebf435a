"""``flight.mcap`` back into the flight record's rows: what ``report`` and ``identify`` read.

The topics of :mod:`flightctl.viewer.topics` together hold every column of the record, each
message tagged with its row (``tick``); joined on it they give the record's rows again, with the
CSV's values (a number as the CSV wrote it, text as text, null as an empty cell). A row is
whole when every topic has it: a row some topic lacks (the viewer queue dropped it, or the file
ends inside it) is left out, as a torn CSV row would be.

Read with mcap's :class:`~mcap.stream_reader.StreamReader`, which needs neither the summary nor
the footer: a file cut by a ``kill -9`` gives every complete chunk, and the torn end is noted
(``truncated``), not an error.
"""

from __future__ import annotations

import csv
import io
import json
import struct
from dataclasses import dataclass, field
from pathlib import Path

from flightctl.runtime.record import COLUMNS
from flightctl.viewer.topics import TOPICS

MCAP_MAGIC = b"\x89MCAP0\r\n"


class McapRecordError(ValueError):
    """A file that holds no flight record (one line)."""


@dataclass
class McapContents:
    """What a flight.mcap held: the rows rebuilt, and how the file ended."""

    rows: list[dict] = field(default_factory=list)  # record column -> CSV cell text
    messages: dict[str, int] = field(default_factory=dict)  # per topic
    schemas: dict[str, str] = field(default_factory=dict)  # topic -> schema name
    log_times_ns: dict[str, list[int]] = field(default_factory=dict)  # per topic, in file order
    truncated: bool = False  # the file ends inside a record (a kill -9): every whole chunk was read
    finished: bool = False  # the footer is there (a clean end)


def is_mcap(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    except OSError:
        return False


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)
    return str(value)


def read_mcap(path: str | Path, times: bool = False) -> McapContents:
    """Every message of ``path``'s flightctl topics, and the rows they make (``times``: keep each
    message's log time too)."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Footer, Message, Schema
    from mcap.stream_reader import StreamReader

    path = Path(path)
    out = McapContents()
    schemas: dict[int, str] = {}
    channels: dict[int, str] = {}
    parts: dict[int, dict[str, dict]] = {}  # tick -> topic -> message
    try:
        fh = open(path, "rb")
    except OSError as exc:
        raise McapRecordError(f"{path}: cannot read ({exc.strerror or exc.__class__.__name__})") from None
    with fh:
        reader = StreamReader(fh, validate_crcs=True)
        try:
            for rec in reader.records:
                if isinstance(rec, Message):
                    topic = channels.get(rec.channel_id)
                    if topic is None:
                        continue
                    doc = json.loads(rec.data)
                    parts.setdefault(int(doc["tick"]), {})[topic] = doc
                    out.messages[topic] = out.messages.get(topic, 0) + 1
                    if times:
                        out.log_times_ns.setdefault(topic, []).append(rec.log_time)
                elif isinstance(rec, Channel):
                    if rec.topic in TOPICS:
                        channels[rec.id] = rec.topic
                        out.schemas[rec.topic] = schemas.get(rec.schema_id, "")
                elif isinstance(rec, Schema):
                    schemas[rec.id] = rec.name
                elif isinstance(rec, Footer):
                    out.finished = True
        except (McapError, EOFError, struct.error, ValueError, KeyError, TypeError) as exc:
            if isinstance(exc, McapError) and exc.__class__.__name__ == "InvalidMagic" and not parts:
                raise McapRecordError(f"{path}: not an MCAP file") from None
            # the torn end of a file cut mid-write (a torn chunk fails its CRC or its decompression)
            out.truncated = True
        except Exception:  # noqa: BLE001 - zstd/lz4 raise their own errors on a torn chunk
            out.truncated = True
    if not channels:
        if out.truncated:  # a kill -9 before the first chunk closed (the flight's first second)
            raise McapRecordError(f"{path}: no complete chunk (the file ends before its first one)")
        raise McapRecordError(f"{path}: no flightctl topics (not a flightctl flight.mcap)")
    for tick in sorted(parts):
        by_topic = parts[tick]
        if len(by_topic) < len(TOPICS):
            continue
        row = {}
        for doc in by_topic.values():
            for k, v in doc.items():
                row[k] = v
        out.rows.append({c: _cell(row.get(c)) for c in COLUMNS})
    return out


def read_mcap_series(path: str | Path) -> dict[str, tuple[list[int], list[dict]]]:
    """Each flightctl topic's messages in file order: (log times in ns, the JSON documents), as a
    viewer plots them (scripts/foxglove_panels.py). A torn end is left out as in :func:`read_mcap`."""
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    channels: dict[int, str] = {}
    out: dict[str, tuple[list[int], list[dict]]] = {t: ([], []) for t in TOPICS}
    with open(path, "rb") as fh:
        try:
            for rec in StreamReader(fh, validate_crcs=True).records:
                if isinstance(rec, Channel) and rec.topic in TOPICS:
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Message) and rec.channel_id in channels:
                    times, docs = out[channels[rec.channel_id]]
                    times.append(rec.log_time)
                    docs.append(json.loads(rec.data))
        except Exception:  # noqa: BLE001 - the torn end of a killed flight's file
            pass
    return out


def record_text(path: str | Path) -> str:
    """The flight record that ``path`` holds, as the CSV text ``flight.csv`` would have."""
    contents = read_mcap(path)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\r\n")
    w.writerow(COLUMNS)
    for row in contents.rows:
        w.writerow([row[c] for c in COLUMNS])
    return buf.getvalue()


def open_record(path: str | Path):
    """A flight record for reading as CSV text: ``flight.csv`` itself, or the rows of a
    ``flight.mcap`` (chosen by content)."""
    path = Path(path)
    if is_mcap(path):
        return io.StringIO(record_text(path), newline="")
    return open(path, newline="", encoding="utf-8")

"""Rebuild an MCAP file that was never finished (a crash, a kill, a full disk).

Every complete record survives a SIGKILL with valid CRCs; the open chunk and the summary are
missing (measured with mcap 1.6). The mcap Python package has no recover function, so this streams the
records that read back cleanly into a new, finished file. An episode that had not ended gets
the outcome "interrupted". The rebuilt file takes the finished name; the .partial goes.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from server.protocol import messages as m

from . import channels as ch
from .decode import decoder_of
from .layout import PARTIAL, finished_path
from .offline import METADATA_KEY, OfflineTracker


class RecoveryError(Exception):
    pass


@dataclass(frozen=True)
class RecoverReport:
    source: Path
    path: Path
    messages: int
    last_log_ns: int  # log time of the last message recovered, 0 when none
    stopped_by: str  # why reading stopped: "" at a clean end, else the error

    def summary(self) -> str:
        end = f"reading stopped at: {self.stopped_by}" if self.stopped_by else "the file ended cleanly"
        return f"{self.source.name} -> {self.path.name}: {self.messages} messages kept ({end})"


def recover_file(source: Path, target: Path) -> RecoverReport:
    """Copy every record of `source` that reads back cleanly into a finished file at `target`."""
    if not source.exists():
        raise RecoveryError(f"{source}: no such file")
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    metadata_names: set[str] = set()
    events: dict[int, bool] = {}  # channel id -> whether it is the events channel
    offline = OfflineTracker()
    messages = 0
    last_log_ns = 0
    stopped_by = ""
    temporary = target.with_name(target.name + ".recovering")
    with open(source, "rb") as stream, open(temporary, "wb") as out:
        if stream.read(8)[:5] != b"\x89MCAP" and source.stat().st_size > 0:
            temporary.unlink(missing_ok=True)
            raise RecoveryError(f"{source}: not an MCAP file")
        stream.seek(0)
        writer = Writer(out, compression=CompressionType.LZ4)
        writer.start(profile=ch.PROFILE, library="sai-console recover")
        try:
            for record in StreamReader(stream, validate_crcs=True).records:
                if isinstance(record, Schema):
                    if record.id not in schemas:
                        schemas[record.id] = writer.register_schema(record.name, record.encoding, record.data)
                elif isinstance(record, Channel):
                    events[record.id] = record.topic == ch.EVENTS.key()
                    if record.id not in channels:
                        schema = schemas.get(record.schema_id, 0)
                        channels[record.id] = writer.register_channel(
                            record.topic, record.message_encoding, schema, record.metadata
                        )
                elif isinstance(record, Message):
                    if record.channel_id in channels:
                        writer.add_message(
                            channels[record.channel_id],
                            record.log_time,
                            record.data,
                            record.publish_time,
                            record.sequence,
                        )
                        messages += 1
                        last_log_ns = max(last_log_ns, record.log_time)
                        if events.get(record.channel_id):
                            offline.feed_event(decoder_of(m.Event)(record.data), record.log_time)
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, record.metadata)
                    metadata_names.add(record.name)
                elif isinstance(record, Attachment):
                    writer.add_attachment(
                        record.create_time, record.log_time, record.name, record.media_type, record.data
                    )
        except Exception as error:
            stopped_by = f"{type(error).__name__}: {error}"[:300]
        if ch.EPISODE_METADATA in metadata_names and ch.OUTCOME_METADATA not in metadata_names:
            writer.add_metadata(
                ch.OUTCOME_METADATA,
                {
                    "outcome": ch.RECOVERED_OUTCOME,
                    "notes": "recovered after the recording stopped without closing the file",
                    "recovered": "true",
                    "last_log_ns": str(last_log_ns),
                    METADATA_KEY: offline.record(),
                },
            )
        writer.finish()
        out.flush()
        os.fsync(out.fileno())
    os.replace(temporary, target)
    return RecoverReport(source, target, messages, last_log_ns, stopped_by)


def recover_partial(partial: Path) -> RecoverReport:
    """Recover NAME.mcap.partial into NAME.mcap and remove the partial file."""
    if not partial.name.endswith(PARTIAL):
        raise RecoveryError(f"{partial} is not a .partial file")
    target = finished_path(partial)
    if target.exists():
        raise RecoveryError(f"{target} exists already; move it away to recover {partial.name}")
    report = recover_file(partial, target)
    partial.unlink()
    return report

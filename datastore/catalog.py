"""What a dataset holds, from each file's summary and metadata index (no full scan), and a
check that reads every message back."""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import DecoderNotFoundError, McapError
from mcap.reader import make_reader

from . import channels as ch
from .decode import DECODE_ERRORS, decode_one, episode_reader
from .layout import DatasetLayout, episode_index
from .offline import METADATA_KEY as OFFLINE_KEY
from .offline import OfflineSpan, parse_spans

# What reading a damaged MCAP file can raise: the mcap library lets struct.error through when a
# cut lands inside a record's length or header.
READ_ERRORS = (McapError, OSError, ValueError, struct.error, EOFError)


class DatasetError(Exception):
    """A missing or unreadable file or directory, said plainly."""


@dataclass(frozen=True)
class EpisodeInfo:
    path: Path
    index: int
    stage: str
    task: str
    teleoperated: str
    operator: str
    outcome: str
    duration_s: float
    size_bytes: int
    messages: int
    start_ns: int
    end_ns: int
    meta: dict[str, str] = field(default_factory=dict)
    end: dict[str, str] = field(default_factory=dict)
    channels: dict[str, int] = field(default_factory=dict)  # topic -> messages

    @property
    def policies(self) -> dict[str, dict[str, str]]:
        return json.loads(self.meta.get("policies", "{}"))

    @property
    def offline(self) -> list[OfflineSpan]:
        """When robots were off the bus (the end record's spans; none before this was recorded)."""
        return parse_spans(self.end.get(OFFLINE_KEY, ""))

    def offline_text(self) -> str:
        """The spans for people: 'A 3.1 s at 12.0 s', 'B from 40.2 s to the end', or '-'."""
        parts = []
        for span in self.offline:
            at = (span.start_ns - self.start_ns) / 1e9
            if span.end_ns < 0:
                parts.append(f"{span.robot} from {at:.1f} s to the end")
            else:
                parts.append(f"{span.robot} {(span.end_ns - span.start_ns) / 1e9:.1f} s at {at:.1f} s")
        return ", ".join(parts) or "-"


def read_info(path: Path) -> EpisodeInfo:
    """An episode's catalogue entry from its summary (fast: seeks, never scans the data)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such episode file")
    try:
        with open(path, "rb") as stream:
            reader = make_reader(stream)
            summary = reader.get_summary()
            if summary is None:
                raise DatasetError(f"{path}: no summary (not finished); run `sai-console data recover {path}`")
            records = {record.name: record.metadata for record in reader.iter_metadata()}
    except READ_ERRORS as error:
        raise DatasetError(f"{path}: unreadable MCAP file ({error}); try `sai-console data recover`") from None
    meta = records.get(ch.EPISODE_METADATA, {})
    end = records.get(ch.OUTCOME_METADATA, {})
    stats = summary.statistics
    topics = {channel.id: channel.topic for channel in summary.channels.values()}
    counts = {topics[cid]: n for cid, n in (stats.channel_message_counts.items() if stats else []) if cid in topics}
    start_ns = stats.message_start_time if stats else 0
    end_ns = stats.message_end_time if stats else 0
    duration = float(end["duration_s"]) if "duration_s" in end else max(0, end_ns - start_ns) / 1e9
    return EpisodeInfo(
        path=path,
        index=int(meta.get("index", episode_index(path) or 0)),
        stage=meta.get("stage", ""),
        task=meta.get("task", ""),
        teleoperated=meta.get("teleoperated", ""),
        operator=meta.get("operator", ""),
        outcome=end.get("outcome", ""),
        duration_s=duration,
        size_bytes=path.stat().st_size,
        messages=stats.message_count if stats else 0,
        start_ns=start_ns,
        end_ns=end_ns,
        meta=meta,
        end=end,
        channels=counts,
    )


def list_episodes(dataset: Path) -> tuple[list[EpisodeInfo], list[str]]:
    """Every finished episode of a dataset, and a message per file that could not be read."""
    layout = DatasetLayout(Path(dataset))
    if not layout.episodes.is_dir():
        raise DatasetError(f"{dataset}: not a dataset directory (no episodes/ inside)")
    infos: list[EpisodeInfo] = []
    problems: list[str] = []
    for path in layout.episode_files():
        try:
            infos.append(read_info(path))
        except DatasetError as error:
            problems.append(str(error))
    problems += [f"{p}: not finished (recording now, or left by a crash)" for p in layout.partial_files()]
    return infos, problems


def check_file(path: Path) -> list[str]:
    """Problems found by reading every record back with CRCs checked; [] when the file is good."""
    path = Path(path)
    if not path.is_file():
        return [f"{path}: no such file"]
    problems: list[str] = []
    try:
        info = read_info(path)
    except DatasetError as error:
        return [str(error)]
    if not info.meta:
        problems.append(f"{path}: no '{ch.EPISODE_METADATA}' metadata record")
    elif info.meta.get("stage") not in ch.STAGES:
        problems.append(f"{path}: unknown stage {info.meta.get('stage')!r}")
    if not info.end:
        problems.append(f"{path}: no '{ch.OUTCOME_METADATA}' metadata record (the episode never ended)")
    counted = 0
    try:
        with open(path, "rb") as stream:
            for schema, channel, message in episode_reader(stream, validate_crcs=True).iter_messages(
                log_time_order=False
            ):
                counted += 1
                name = schema.name if schema is not None else "none"
                try:
                    decode_one(schema, channel, message.data)
                except DecoderNotFoundError:
                    problems.append(f"{path}: {channel.topic} has schema {name!r}, which the recorder never writes")
                    break
                except DECODE_ERRORS as error:
                    where = f"message {message.sequence} on {channel.topic}"
                    problems.append(f"{path}: {where} does not decode as {name}: {error}")
                    break
    except READ_ERRORS as error:
        problems.append(f"{path}: reading failed after {counted} messages: {error}")
    if counted != info.messages:
        problems.append(f"{path}: {counted} messages read, the summary says {info.messages}")
    return problems

"""One MCAP file being written: channels registered on first use, flushed on demand, renamed
from NAME.mcap.partial to NAME.mcap when finished. Used only from the recorder's thread."""

from __future__ import annotations

import contextlib
import errno
import os
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import msgspec
from google.protobuf.message import Message as ProtoMessage
from mcap.writer import CompressionType, Writer

from server.protocol import messages as m

from . import channels as ch
from .file_locks import create_locked
from .layout import partial_path

CHUNK_SIZE = 1024 * 1024  # a chunk is also closed by every flush (the recorder flushes on a timer)


class RecordingError(Exception):
    """Writing failed (disk full, file gone); the message says what to do."""


def describe_os_error(error: OSError, path: Path) -> str:
    if error.errno == errno.ENOSPC:
        return f"disk full while writing {path}: free space, then start a new episode (earlier episodes are intact)"
    return f"cannot write {path}: {error.strerror or error}"


class McapFile:
    def __init__(self, path: Path, opener: Any = open) -> None:
        """`path` is the finished name; data goes to `path`.partial until finish(), which this
        process holds locked while it writes (file_locks.py). FileExistsError if that is taken."""
        self.path = path
        self.partial = partial_path(path)
        try:
            self._stream: IO[bytes] = create_locked(self.partial, opener)
        except FileExistsError:
            raise
        except OSError as error:
            raise RecordingError(describe_os_error(error, self.partial)) from error
        self._writer = Writer(self._stream, chunk_size=CHUNK_SIZE, compression=CompressionType.LZ4)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self.messages = 0
        self.bytes_in = 0
        try:
            self.guard(lambda: self._writer.start(profile=ch.PROFILE, library="sai-console"))
        except RecordingError:
            self.discard()
            raise

    def guard(self, action: Any) -> Any:
        try:
            return action()
        except OSError as error:
            raise RecordingError(describe_os_error(error, self.partial)) from error

    def _channel_id(self, topic: str) -> int:
        channel_id = self._channels.get(topic)
        if channel_id is not None:
            return channel_id
        channel = ch.channel_of(topic)
        if channel.proto is not None:
            name = channel.proto.DESCRIPTOR.full_name
            encoding, schema_encoding, data = ch.PROTOBUF, "protobuf", ch.proto_schema(channel.proto)
        else:
            assert channel.message is not None
            name = ch.schema_name(channel.message)
            encoding, schema_encoding, data = ch.JSON, "jsonschema", ch.json_schema(channel.message)
        schema_id = self._schemas.get(name)
        if schema_id is None:
            schema_id = self.guard(lambda: self._writer.register_schema(name, schema_encoding, data))
            self._schemas[name] = schema_id
        channel_id = self.guard(lambda: self._writer.register_channel(topic, encoding, schema_id))
        self._channels[topic] = channel_id
        return channel_id

    def write(
        self, topic: str, message: msgspec.Struct | ProtoMessage | bytes, log_ns: int, publish_ns: int = 0
    ) -> None:
        """log_ns: when the console received it; publish time: the source stamp in the message's
        header (`publish_ns` for protobuf messages, which have none of ours). `bytes` are a
        message already encoded as the channel's schema."""
        header = getattr(message, "header", None)
        publish_ns = header.stamp_ns if isinstance(header, m.Header) else (publish_ns or log_ns)
        if isinstance(message, bytes):
            data = message
        elif isinstance(message, ProtoMessage):
            data = message.SerializeToString()
        elif isinstance(message, m.CameraFrame):
            data = ch.encode_image(message)
        else:
            data = ch.encode_json(message)
        channel_id = self._channel_id(topic)
        sequence = self._sequence.get(channel_id, 0)
        self._sequence[channel_id] = sequence + 1
        self.guard(lambda: self._writer.add_message(channel_id, log_ns, data, publish_ns, sequence))
        self.messages += 1
        self.bytes_in += len(data)

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self.guard(lambda: self._writer.add_metadata(name, data))

    def attachment(self, name: str, media_type: str, data: bytes, log_ns: int) -> None:
        self.guard(lambda: self._writer.add_attachment(log_ns, log_ns, name, media_type, data))

    def flush(self) -> None:
        """Everything so far reaches the OS: a SIGKILL from here on loses nothing before it."""
        self.guard(self._writer.flush)

    def finish(self) -> Path:
        """Write the summary, close, and rename into place. Returns the finished path."""

        def close() -> None:
            self._writer.finish()
            self._stream.flush()
            os.fsync(self._stream.fileno())
            os.replace(self.partial, self.path)  # still locked: no console takes it for a crash's
            self._stream.close()

        self.guard(close)
        return self.path

    def discard(self) -> None:
        """Close and delete the .partial file: for a file that never held data worth keeping (an
        episode whose start failed), so that a failed start leaves nothing behind."""
        self.abandon()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.partial)

    def abandon(self) -> None:
        """Close after a failure, leaving the .partial file for `data recover`."""
        with contextlib.suppress(OSError):
            self._stream.close()


def claim_file(
    path_of: Callable[[int], Path], first: int, opener: Any = open, tries: int | None = None
) -> tuple[McapFile, int] | None:
    """A new file at the first free `path_of(n)` from n = `first` on, and its n: free when neither
    its .partial file (another writer's) nor the finished file exists, so two writers never
    finish the same name. None when `tries` names in a row were taken."""
    n = first
    while tries is None or n < first + tries:
        path = path_of(n)
        try:
            file = McapFile(path, opener)
        except FileExistsError:  # its .partial file: another writer has it
            n += 1
            continue
        if not path.exists():
            return file, n
        file.discard()  # finished by another writer between the choice of n and the claim
        n += 1
    return None

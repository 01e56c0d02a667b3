"""The one typed decode path for everything that reads episodes (the training reader, the catalog's
check, review, label proposals, metrics, the export): each channel's messages decode to the type
the recorder wrote them from, chosen by the channel's schema name through mcap's decoder plug-in.

A JSON channel decodes to its server.protocol.messages Struct, with the same validation as on the
bus (a message that decodes is well formed); a Foxglove channel to its protobuf class. A schema
this project never writes has no decoder: reading it raises mcap's DecoderNotFoundError.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from functools import cache
from typing import IO, Any, TypeVar

import msgspec
from google.protobuf.message import DecodeError
from google.protobuf.message import Message as ProtoMessage
from mcap.decoder import DecoderFactory
from mcap.exceptions import DecoderNotFoundError
from mcap.reader import McapReader, make_reader
from mcap.records import Channel, Schema

from . import channels as ch

STRUCTS: dict[str, type[msgspec.Struct]] = {
    ch.schema_name(channel.message): channel.message for channel in ch.CHANNELS if channel.message is not None
}
PROTOS: dict[str, type[ProtoMessage]] = {
    channel.proto.DESCRIPTOR.full_name: channel.proto for channel in ch.CHANNELS if channel.proto is not None
}


StructT = TypeVar("StructT", bound=msgspec.Struct)
DECODE_ERRORS = (msgspec.DecodeError, DecodeError)  # msgspec's ValidationError is a DecodeError


@cache
def decoder_of(struct: type[StructT]) -> Callable[[bytes], StructT]:
    """The decoder of one recorded JSON type (for readers of raw records, e.g. recovery)."""
    return msgspec.json.Decoder(struct).decode


class EpisodeDecoders(DecoderFactory):
    """mcap's decoder plug-in for the recorder's schemas."""

    def decoder_for(self, message_encoding: str, schema: Schema | None) -> Callable[[bytes], Any] | None:
        if schema is None:
            return None
        if message_encoding == ch.JSON and schema.name in STRUCTS:
            return decoder_of(STRUCTS[schema.name])
        if message_encoding == ch.PROTOBUF and schema.name in PROTOS:
            return PROTOS[schema.name].FromString
        return None


_FACTORY = EpisodeDecoders()


def decode_one(schema: Schema | None, channel: Channel, data: bytes) -> Any:
    """One raw message of a reader's iter_messages, as its recorded type."""
    decode = _FACTORY.decoder_for(channel.message_encoding, schema)
    if decode is None:
        raise DecoderNotFoundError(f"{channel.topic}: no decoder for schema {schema.name if schema else None!r}")
    return decode(data)


def episode_reader(stream: IO[bytes], validate_crcs: bool = False) -> McapReader:
    """An mcap reader of an episode whose iter_decoded_messages yields the recorded types."""
    return make_reader(stream, validate_crcs=validate_crcs, decoder_factories=[EpisodeDecoders()])


def decoded(
    reader: McapReader, topics: list[str] | None = None, log_time_order: bool = True
) -> Iterator[tuple[str, int, int, Any]]:
    """(topic, log time, publish time, the message as its recorded type) of each message."""
    for _schema, channel, message, value in reader.iter_decoded_messages(topics=topics, log_time_order=log_time_order):
        yield channel.topic, message.log_time, message.publish_time, value

"""Encoding, and decoding that validates: bad messages become counted, logged rejections."""

from __future__ import annotations

import logging
import threading
import time
from collections import defaultdict
from dataclasses import dataclass
from typing import Generic, TypeVar

import msgspec

from .messages import SCHEMA_VERSION

T = TypeVar("T", bound=msgspec.Struct)
log = logging.getLogger("sai.protocol")

REASONS = (
    "malformed",  # not msgpack, wrong types, missing fields
    "unknown_field",
    "unknown_version",
    "wrong_size",
    "non_finite",
    "out_of_limits",
    "invalid",  # semantically wrong (unknown robot id, bad image size, ...)
    "wrong_robot",  # a robot-keyed topic carrying another robot's header
    "stale",  # older than the receiver's age limit
    "out_of_order",  # seq not above the last accepted seq from that publisher
)

_encoder = msgspec.msgpack.Encoder()


def encode(message: msgspec.Struct) -> bytes:
    return _encoder.encode(message)


class Rejected(Exception):
    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


class _HeaderVersion(msgspec.Struct):
    version: int = SCHEMA_VERSION


class _VersionProbe(msgspec.Struct):
    header: _HeaderVersion | None = None


_probe_decoder = msgspec.msgpack.Decoder(_VersionProbe)


def _classify(error: msgspec.DecodeError, payload: bytes) -> Rejected:
    text = str(error)
    try:
        probe = _probe_decoder.decode(payload)
        if probe.header is not None and probe.header.version != SCHEMA_VERSION:
            return Rejected("unknown_version", f"schema version {probe.header.version}, expected {SCHEMA_VERSION}")
    except msgspec.DecodeError:
        pass
    for reason in REASONS:
        if text.startswith(f"{reason}: "):
            return Rejected(reason, text[len(reason) + 2 :])
    if "unknown field" in text:
        return Rejected("unknown_field", text)
    return Rejected("malformed", text)


class Decoder(Generic[T]):
    """Decodes one message type; raises Rejected with a reason from REASONS."""

    def __init__(self, message_type: type[T]) -> None:
        self.message_type = message_type
        self._decoder = msgspec.msgpack.Decoder(message_type)

    def decode(self, payload: bytes) -> T:
        try:
            return self._decoder.decode(payload)
        except msgspec.DecodeError as error:
            raise _classify(error, payload) from None


@dataclass
class _LogGate:
    last: float = 0.0
    suppressed: int = 0


class RejectionStats:
    """Per-topic, per-reason rejection counters with rate-limited logging. Thread-safe."""

    def __init__(self, log_interval_s: float = 5.0) -> None:
        self._counts: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
        self._gates: dict[tuple[str, str], _LogGate] = {}
        self._lock = threading.Lock()
        self._log_interval_s = log_interval_s

    def record(self, topic: str, rejection: Rejected) -> None:
        now = time.monotonic()
        with self._lock:
            self._counts[topic][rejection.reason] += 1
            gate = self._gates.setdefault((topic, rejection.reason), _LogGate(last=-1e9))
            if now - gate.last < self._log_interval_s:
                gate.suppressed += 1
                return
            suppressed, gate.suppressed, gate.last = gate.suppressed, 0, now
        more = f" (+{suppressed} more since last report)" if suppressed else ""
        log.warning("rejected message on %s: %s%s", topic, rejection, more)

    def snapshot(self) -> dict[str, dict[str, int]]:
        with self._lock:
            return {topic: dict(reasons) for topic, reasons in self._counts.items()}

    def total(self) -> int:
        with self._lock:
            return sum(sum(r.values()) for r in self._counts.values())

"""Invalid payloads for a topic, made from one valid message of its type: random bytes, a cut-off
encoding, NaN or a wrong length in a vector, an unknown schema version, an unknown field, a
negative stamp. Each one is checked against the decoder every subscriber uses, so every payload
is invalid by construction: a node that acted on one would be acting on invalid input."""

from __future__ import annotations

import random
from collections.abc import Callable
from typing import Any

import msgspec

from server.protocol.codec import Decoder, Rejected, encode

Builtins = dict[str, Any]


def _vectors(message: Builtins) -> list[str]:
    return [k for k, v in message.items() if isinstance(v, list) and v and all(isinstance(x, float) for x in v)]


def _random_bytes(_: Builtins, valid: bytes, rng: random.Random) -> bytes:
    return rng.randbytes(rng.randrange(0, 2 * len(valid) + 1))


def _truncated(_: Builtins, valid: bytes, rng: random.Random) -> bytes:
    return valid[: rng.randrange(0, len(valid))]


def _pick_vector(message: Builtins, rng: random.Random) -> tuple[str, list[float]] | None:
    fields = _vectors(message)
    if not fields:
        return None
    field = rng.choice(fields)
    return field, list(message[field])


def _non_finite(message: Builtins, _: bytes, rng: random.Random) -> Builtins | None:
    picked = _pick_vector(message, rng)
    if picked is None:
        return None
    field, vector = picked
    vector[rng.randrange(len(vector))] = rng.choice([float("nan"), float("inf"), float("-inf")])
    return {**message, field: vector}


def _wrong_length(message: Builtins, _: bytes, rng: random.Random) -> Builtins | None:
    picked = _pick_vector(message, rng)
    if picked is None:
        return None
    field, vector = picked
    return {**message, field: vector[:-1] if rng.random() < 0.5 else [*vector, 0.0]}


def _bad_version(message: Builtins, _: bytes, rng: random.Random) -> Builtins:
    return {**message, "header": {**message["header"], "version": rng.choice([0, 2, 99])}}


def _unknown_field(message: Builtins, _: bytes, rng: random.Random) -> Builtins:
    return {**message, f"extra_{rng.randrange(1000)}": 1}


def _negative_stamp(message: Builtins, _: bytes, rng: random.Random) -> Builtins:
    return {**message, "header": {**message["header"], "stamp_ns": -rng.randrange(1, 10**12)}}


MUTATIONS: list[Callable[[Builtins, bytes, random.Random], bytes | Builtins | None]] = [
    _random_bytes,
    _truncated,
    _non_finite,
    _wrong_length,
    _bad_version,
    _unknown_field,
    _negative_stamp,
]


def invalid_payloads(template: msgspec.Struct, count: int, seed: int) -> list[bytes]:
    """`count` payloads, each rejected by the decoder of `template`'s type."""
    rng = random.Random(seed)
    decoder = Decoder(type(template))
    valid = encode(template)
    message: Builtins = msgspec.to_builtins(template)
    out: list[bytes] = []
    while len(out) < count:
        made = rng.choice(MUTATIONS)(message, valid, rng)
        if made is None:
            continue
        payload = made if isinstance(made, bytes) else msgspec.msgpack.encode(made)
        try:
            decoder.decode(payload)
        except Rejected:
            out.append(payload)
    return out

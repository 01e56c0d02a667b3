"""Zenoh sessions from explicit endpoints, and typed, validating publish/subscribe/query helpers."""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Callable
from typing import Any, Generic, TypeVar

import msgspec
import zenoh

from .bus_config import DEFAULT_ENDPOINT, EPHEMERAL_LISTEN, SHORT_LEASE_MS, BusConfig
from .bus_security import BusJoinError, why_no_link
from .codec import Decoder, Rejected, RejectionStats, encode
from .messages import Header
from .topics import Delivery, Query, Role, Topic, liveliness_key

__all__ = ["DEFAULT_ENDPOINT", "EPHEMERAL_LISTEN", "SHORT_LEASE_MS", "Bus", "BusConfig", "BusError", "TypedPublisher"]

T = TypeVar("T", bound=msgspec.Struct)
R = TypeVar("R", bound=msgspec.Struct)
log = logging.getLogger("sai.bus")
JOIN_CHECK_S = 2.0  # a node with connect endpoints and no peer after this long says why


def _qos(delivery: Delivery) -> dict[str, Any]:
    if delivery is Delivery.PREVIEW:
        return {"congestion_control": zenoh.CongestionControl.DROP, "priority": zenoh.Priority.DATA_LOW}
    return {"congestion_control": zenoh.CongestionControl.BLOCK, "priority": zenoh.Priority.DATA_HIGH}


class SeqCounter:
    """Per-publisher sequence numbers, starting at 0."""

    def __init__(self) -> None:
        self._next = 0
        self._lock = threading.Lock()

    def peek(self) -> int:
        """The seq the next message will carry."""
        with self._lock:
            return self._next

    def next(self) -> int:
        with self._lock:
            value = self._next
            self._next += 1
            return value


class TypedPublisher(Generic[T]):
    def __init__(self, session: zenoh.Session, topic: Topic[T], key: str) -> None:
        self.topic = topic
        self.key = key
        self.seq = SeqCounter()
        self._publisher = session.declare_publisher(key, **_qos(topic.delivery))

    def put(self, message: T) -> None:
        self._publisher.put(encode(message))

    def put_raw(self, payload: bytes) -> None:
        """Send bytes as they are (conformance tests use it to send malformed messages)."""
        self._publisher.put(payload)

    def close(self) -> None:
        self._publisher.undeclare()


class Bus:
    """One Zenoh session plus the project's typed helpers. Close it, or use it as a context."""

    def __init__(self, config: BusConfig) -> None:
        self.config = config
        try:
            self.session = zenoh.open(config.to_zenoh())
        except zenoh.ZError as error:  # a client with no router, say: name the reason Zenoh does not
            reasons = "; ".join(f"{e}: {why_no_link(e, config)}" for e in config.connect)
            raise BusJoinError(f"cannot join the bus ({error}){': ' + reasons if reasons else ''}") from None
        self.stats = RejectionStats()
        self._declared: list[Any] = []
        self.join_problems: list[str] = []  # why no link came up to the connect endpoints, once checked
        if config.connect:
            threading.Thread(target=self._check_joined, name="bus-join-check", daemon=True).start()

    def _check_joined(self) -> None:
        """Zenoh retries a refused link in silence: a node that is still alone after JOIN_CHECK_S
        probes each endpoint and logs why (a certificate, a password, nobody there)."""
        threading.Event().wait(JOIN_CHECK_S)
        if self.session.is_closed() or self.has_peers():
            return
        for endpoint in self.config.connect:
            problem = f"{endpoint}: {why_no_link(endpoint, self.config)}"
            self.join_problems.append(problem)
            log.warning("no link to the bus yet (Zenoh keeps retrying): %s", problem)

    def has_peers(self) -> bool:
        """Whether this session has a link to any other node (peer or router)."""
        try:
            info = self.session.info
            return bool(list(info.peers_zid()) or list(info.routers_zid()))
        except zenoh.ZError:  # closed meanwhile
            return False

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def close(self) -> None:
        for entity in reversed(self._declared):
            with contextlib.suppress(Exception):  # already gone with the session
                entity.undeclare()
        self._declared.clear()
        if not self.session.is_closed():
            try:
                self.session.close()
            except zenoh.ZError as error:  # a frozen peer can stall the close handshake
                log.warning("zenoh session close: %s", error)

    def undeclare(self, entity: Any) -> None:
        """Undeclare one subscriber, queryable, token or publisher before the session closes
        (a client that comes and goes on a long-lived session)."""
        target = entity._publisher if isinstance(entity, TypedPublisher) else entity
        with contextlib.suppress(ValueError):
            self._declared.remove(target)
        with contextlib.suppress(Exception):  # already gone with the session
            target.undeclare()

    def publisher(self, topic: Topic[T], **parts: str) -> TypedPublisher[T]:
        pub = TypedPublisher(self.session, topic, topic.key(**parts))
        self._declared.append(pub._publisher)
        return pub

    def subscribe(
        self,
        topic: Topic[T],
        callback: Callable[[T, str], None],
        *,
        key: str | None = None,
        expected_robot: str | None = None,
        on_reject: Callable[[str, Rejected], None] | None = None,
        **parts: str,
    ) -> Any:
        """Deliver only valid messages to `callback(message, key)`; count the rest."""
        decoder = Decoder(topic.message)
        key_expr = key or topic.key(**parts)

        def handle(sample: zenoh.Sample) -> None:
            sample_key = str(sample.key_expr)
            try:
                message = decoder.decode(sample.payload.to_bytes())
                header: Header | None = getattr(message, "header", None)
                if expected_robot is not None and header is not None and header.robot != expected_robot:
                    raise Rejected("wrong_robot", f"header robot {header.robot!r} on {sample_key}")
            except Rejected as rejection:
                self.stats.record(sample_key, rejection)
                if on_reject is not None:
                    on_reject(sample_key, rejection)
                return
            try:
                callback(message, sample_key)
            except Exception:
                log.exception("subscriber callback for %s failed", sample_key)

        sub = self.session.declare_subscriber(key_expr, handle)
        self._declared.append(sub)
        return sub

    def serve(self, query: Query[T], handler: Callable[[T], msgspec.Struct], **parts: str) -> Any:
        """Answer `query` with handler(request); invalid requests get an error reply."""
        decoder = Decoder(query.request)
        key_expr = query.key(**parts)

        def handle(zquery: zenoh.Query) -> None:
            # A Zenoh query is finished (its final reply sent to the caller) only when the query
            # object is dropped. Left to Python, a traceback or any reference cycle that reaches
            # this frame keeps it alive until the cyclic GC runs, seconds later, and the caller
            # times out although its reply was sent. Drop it explicitly, whatever happened.
            try:
                self._answer(zquery, key_expr, decoder, handler)
            finally:
                zquery.drop()

        queryable = self.session.declare_queryable(key_expr, handle)
        self._declared.append(queryable)
        return queryable

    def _answer(
        self, zquery: zenoh.Query, key_expr: str, decoder: Decoder[T], handler: Callable[[T], msgspec.Struct]
    ) -> None:
        payload = zquery.payload.to_bytes() if zquery.payload is not None else b""
        try:
            request = decoder.decode(payload)
        except Rejected as rejection:
            self.stats.record(key_expr, rejection)
            zquery.reply_err(str(rejection).encode())
            return
        try:
            reply = handler(request)
        except Exception as error:
            log.exception("query handler for %s failed", key_expr)
            zquery.reply_err(f"handler_error: {error}".encode())
            return
        zquery.reply(key_expr, encode(reply))

    def request(self, query: Query[T], request: T, reply_type: type[R], timeout_s: float = 2.0, **parts: str) -> R:
        """Send one query and return its single reply; raises BusError on no/err reply."""
        key_expr = query.key(**parts)
        replies = self.session.get(key_expr, payload=encode(request), timeout=timeout_s)
        for reply in replies:
            if reply.ok is not None:
                return Decoder(reply_type).decode(reply.ok.payload.to_bytes())
            error = reply.err.payload.to_bytes().decode(errors="replace") if reply.err else "?"
            raise BusError(f"{key_expr}: {error}")
        raise BusError(f"{key_expr}: no reply within {timeout_s} s (is the backend running?)")

    def declare_alive(self, role: Role, name: str) -> Any:
        token = self.session.liveliness().declare_token(liveliness_key(role, name))
        self._declared.append(token)
        return token

    def alive(self, role: Role, name: str, timeout_s: float = 1.0) -> bool:
        replies = self.session.liveliness().get(liveliness_key(role, name), timeout=timeout_s)
        return any(reply.ok is not None for reply in replies)

    def watch_alive(self, key_expr: str, callback: Callable[[str, bool], None]) -> Any:
        """callback(key, alive) for every token matching key_expr, present ones included."""

        def handle(sample: zenoh.Sample) -> None:
            callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        sub = self.session.liveliness().declare_subscriber(key_expr, handle, history=True)
        self._declared.append(sub)
        return sub


class BusError(RuntimeError):
    pass

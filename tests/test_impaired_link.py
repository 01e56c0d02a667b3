"""The user-space impaired link's arithmetic, on packet sockets instead of TUN devices (the
forwarder only reads and writes file descriptors): each packet is delayed by delay +- jitter,
about `loss` of them are dropped, and each direction keeps its order."""

from __future__ import annotations

import socket

import pytest

from harness.impaired_link import Forwarder, Impairment

PACKETS = 4000


def packet_pair() -> tuple[socket.socket, socket.socket]:
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    a.setblocking(False)
    b.setblocking(False)
    return a, b


def test_packets_are_delayed_within_the_jitter_dropped_at_the_loss_rate_and_kept_in_order() -> None:
    (left_app, left_end), (right_end, right_app) = packet_pair(), packet_pair()
    forwarder = Forwarder((left_end.fileno(), right_end.fileno()), Impairment(20.0, 5.0, 0.01), seed=1)
    sent_at: dict[int, float] = {}
    arrived: list[tuple[int, float]] = []
    now = 0.0
    for i in range(PACKETS):  # one packet a millisecond, left to right
        now = i / 1000.0
        left_app.send(i.to_bytes(4, "big"))
        sent_at[i] = now
        forwarder.take(left_end.fileno(), now)
        forwarder.send_due(now)
        while True:
            try:
                arrived.append((int.from_bytes(right_app.recv(16), "big"), now))
            except BlockingIOError:
                break
    forwarder.send_due(now + 1.0)
    while True:
        try:
            arrived.append((int.from_bytes(right_app.recv(16), "big"), now + 1.0))
        except BlockingIOError:
            break
    order = [i for i, _ in arrived]
    assert order == sorted(order), "one direction keeps its order"
    lost = PACKETS - len(arrived)
    assert lost == forwarder.dropped and 0.005 * PACKETS <= lost <= 0.02 * PACKETS, f"{lost} of {PACKETS} dropped"
    delays_ms = [(at - sent_at[i]) * 1000.0 for i, at in arrived if at < now + 1.0]
    assert min(delays_ms) >= 15.0 - 1.0 and max(delays_ms) <= 25.0 + 1.0, "delay +- jitter, to the 1 ms step"
    for sock in (left_app, left_end, right_end, right_app):
        sock.close()


def test_an_impossible_impairment_is_refused() -> None:
    with pytest.raises(ValueError, match="jitter <= delay"):
        Impairment(delay_ms=5.0, jitter_ms=10.0)
    with pytest.raises(ValueError, match="0 <= loss < 1"):
        Impairment(loss=1.0)

"""A network link with delay, jitter and loss, in user space: the kernel here has no netem.

Two TUN devices (raw IP packets, no link layer) are created per link, one for each end; the
caller moves one end into a network namespace and addresses both. Every packet read from one end
is written to the other after `delay_ms` plus a uniform jitter of +-`jitter_ms`, or dropped with
probability `loss`; packets of one direction keep their order (a late packet delays the ones
behind it, as a real queue does), so TCP sees delay, jitter and loss as it would on a real link
and recovers as it would. Run as `python -m harness.impaired_link NAME_A NAME_B ...` (root): it
prints "ready" once the devices exist and forwards until killed; the devices vanish with it.
"""

from __future__ import annotations

import argparse
import fcntl
import heapq
import os
import random
import selectors
import struct
import sys
import time
from dataclasses import dataclass

TUNSETIFF = 0x400454CA
IFF_TUN = 0x0001
IFF_NO_PI = 0x1000
MAX_PACKET = 65535


def open_tun(name: str) -> int:
    """A TUN device named `name` (raw IP, no packet header), non-blocking; it lives while the fd does."""
    fd = os.open("/dev/net/tun", os.O_RDWR | os.O_NONBLOCK)
    fcntl.ioctl(fd, TUNSETIFF, struct.pack("16sH", name.encode(), IFF_TUN | IFF_NO_PI))
    return fd


@dataclass(frozen=True)
class Impairment:
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    loss: float = 0.0  # probability a packet is dropped, each direction

    def __post_init__(self) -> None:
        if not 0.0 <= self.loss < 1.0 or self.delay_ms < 0 or not 0 <= self.jitter_ms <= self.delay_ms:
            raise ValueError(f"an impairment needs 0 <= loss < 1 and 0 <= jitter <= delay: {self}")


class Forwarder:
    """Both directions of one link, each a FIFO of packets with their due times."""

    def __init__(self, fds: tuple[int, int], impairment: Impairment, seed: int) -> None:
        self.fds = fds
        self.impairment = impairment
        self.random = random.Random(seed)
        self._queue: list[tuple[float, int, int, bytes]] = []  # (due, order, out fd, packet)
        self._last_due = {fds[0]: 0.0, fds[1]: 0.0}  # per out fd: keeps each direction in order
        self._order = 0
        self.forwarded = 0
        self.dropped = 0

    def take(self, in_fd: int, now: float) -> None:
        out_fd = self.fds[1] if in_fd == self.fds[0] else self.fds[0]
        while True:
            try:
                packet = os.read(in_fd, MAX_PACKET)
            except BlockingIOError:
                return
            if self.random.random() < self.impairment.loss:
                self.dropped += 1
                continue
            imp = self.impairment
            delay = imp.delay_ms + self.random.uniform(-imp.jitter_ms, imp.jitter_ms)
            due = max(now + delay / 1000.0, self._last_due[out_fd])
            self._last_due[out_fd] = due
            self._order += 1
            heapq.heappush(self._queue, (due, self._order, out_fd, packet))

    def send_due(self, now: float) -> float | None:
        """Write every packet due by `now`; seconds until the next one (None: none queued)."""
        while self._queue and self._queue[0][0] <= now:
            _, _, out_fd, packet = heapq.heappop(self._queue)
            try:
                os.write(out_fd, packet)
                self.forwarded += 1
            except OSError:  # the device is down (its namespace went first): the packet is lost
                self.dropped += 1
        return self._queue[0][0] - now if self._queue else None


def run(names: tuple[str, str], impairment: Impairment, seed: int) -> None:
    fds = (open_tun(names[0]), open_tun(names[1]))
    forwarder = Forwarder(fds, impairment, seed)
    selector = selectors.DefaultSelector()
    for fd in fds:
        selector.register(fd, selectors.EVENT_READ)
    print("ready", flush=True)
    timeout: float | None = None
    while True:
        for key, _ in selector.select(timeout):
            forwarder.take(key.fd, time.monotonic())  # type: ignore[arg-type]  # fds are ints here
        timeout = forwarder.send_due(time.monotonic())


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("end_a")
    parser.add_argument("end_b")
    parser.add_argument("--delay-ms", type=float, default=0.0)
    parser.add_argument("--jitter-ms", type=float, default=0.0)
    parser.add_argument("--loss", type=float, default=0.0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    try:
        run((args.end_a, args.end_b), Impairment(args.delay_ms, args.jitter_ms, args.loss), args.seed)
    except KeyboardInterrupt:
        sys.exit(0)


if __name__ == "__main__":
    main()

"""Zenoh helpers with a real session: the queued subscriber of the launcher and the simhub."""

from __future__ import annotations

import time

from swarmloc.net import QueuedSubscriber, ZenohOptions, declare_publisher, free_port, loopback, open_session


def test_queued_subscriber_holds_samples_until_drained_and_survives_a_bad_one():
    got: list[bytes] = []

    def handle(sample) -> None:
        raw = sample.payload.to_bytes()
        if raw == b"bad":
            raise ValueError("a sample the reader cannot take")
        got.append(raw)

    with open_session(ZenohOptions("peer", (loopback(free_port()),), ())) as session:
        sub = QueuedSubscriber(session, "swarmloc/test/queued", handle)
        pub = declare_publisher(session, "swarmloc/test/queued")
        for raw in (b"one", b"bad", b"two"):
            pub.put(raw)
        time.sleep(0.2)
        assert got == []  # nothing is handled on Zenoh's thread
        deadline = time.monotonic() + 5.0
        n = 0
        while n < 3 and time.monotonic() < deadline:
            n += sub.drain()
            time.sleep(0.01)
        assert n == 3
        assert got == [b"one", b"two"]  # in order, the bad one counted and skipped
        assert sub.errors == 1 and "ValueError" in sub.last_error
        pub.put(b"three")
        time.sleep(0.2)
        sub.undeclare()  # drains what is left first
        assert got == [b"one", b"two", b"three"]
        assert sub.drain() == 0  # and is a no-op afterwards

"""Zenoh sessions for real: the queued subscriber of the launcher and the
simhub, and the direct callbacks of every process."""

from __future__ import annotations

import threading
import time

from protocol.session import QueuedSubscriber, ZenohOptions, declare_publisher, direct, free_port, loopback, open_session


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


def test_direct_callbacks_run_on_zenohs_thread_in_order():
    got: list[tuple[int, bytes]] = []

    def on_sample(sample) -> None:
        got.append((threading.get_ident(), sample.payload.to_bytes()))

    port = free_port()
    with open_session(ZenohOptions("peer", (loopback(port),), ())) as sub_side, \
            open_session(ZenohOptions("peer", (), (loopback(port),))) as pub_side:
        sub_side.declare_subscriber("swarmloc/test/direct", direct(on_sample))
        pub = declare_publisher(pub_side, "swarmloc/test/direct")
        deadline = time.monotonic() + 10.0
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.02)  # messages published before the route is up are lost
        for n in range(20):
            pub.put(b"%d" % n)
        deadline = time.monotonic() + 10.0
        while len(got) < 20 and time.monotonic() < deadline:
            time.sleep(0.02)
    assert [raw for _, raw in got] == [b"%d" % n for n in range(20)]  # every one, in order
    assert all(ident != threading.get_ident() for ident, _ in got)  # on Zenoh's thread, not ours

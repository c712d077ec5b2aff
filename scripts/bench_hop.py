#!/usr/bin/env python3
"""The floor under real-time latency: one Zenoh hop between two processes.

A publisher process sends small messages stamped with the wall clock, at a
given rate; a subscriber process (with swarmloc's own session set-up:
loopback, multicast off, one Zenoh thread) records each message's age on
arrival. Nothing else runs. At 20 Hz both processes sleep between
messages, as the agents do between steps, so each hop starts cold.

    python scripts/bench_hop.py                 # 20 Hz and 1 kHz, prints a table and a JSON line
    python scripts/bench_hop.py --rates 20      # one rate

A corrected estimate needs three such hops one after the other (sensors to
the observer, its request, the reply), plus the work in between; one, when
the observer fuses the anchor's belief kept from earlier in its period.
"""

from __future__ import annotations

import argparse
import json
import statistics
import struct
import subprocess
import sys
import time
from pathlib import Path


_KEY = "swarmloc/bench/hop"
_WARM_UP = 20  # first messages not counted: connections warming up
_STAMP = struct.Struct("<d")


def _session(listen: str | None, connect: str | None):
    from protocol.session import ZenohOptions, open_session

    return open_session(ZenohOptions("peer", (listen,) if listen else (), (connect,) if connect else ()))


def run_subscriber(port: int, n: int) -> None:
    from protocol.session import direct, loopback

    ages: list[float] = []

    def on_sample(sample) -> None:
        now = time.time()
        ages.append(now - _STAMP.unpack_from(sample.payload.to_bytes())[0])

    with _session(loopback(port), None) as s:
        s.declare_subscriber(_KEY, direct(on_sample))
        token = s.liveliness().declare_token(_KEY + "/sub")
        deadline = time.monotonic() + 60.0
        while len(ages) < n + _WARM_UP and time.monotonic() < deadline:
            time.sleep(0.05)
        token.undeclare()
    print(json.dumps([a * 1e3 for a in ages]), flush=True)


def run_publisher(port: int, n: int, rate_hz: float) -> None:
    from protocol.session import declare_publisher, loopback

    with _session(None, loopback(port)) as s:
        pub = declare_publisher(s, _KEY)
        deadline = time.monotonic() + 20.0
        while not any(r.ok is not None for r in s.liveliness().get(_KEY + "/sub", timeout=0.5)):
            if time.monotonic() > deadline:
                raise SystemExit("bench_hop: the subscriber never came up")
        time.sleep(0.3)  # the subscription travels after the token
        period_s = 1.0 / rate_hz
        t0 = time.monotonic()
        for i in range(n + _WARM_UP + 50):  # a margin for messages sent before the route was complete
            while (wait_s := t0 + i * period_s - time.monotonic()) > 0:
                time.sleep(wait_s)
            pub.put(_STAMP.pack(time.time()) + bytes(150))


def measure(rate_hz: float, n: int) -> dict:
    from protocol.session import free_port

    port = free_port()
    me = [sys.executable, str(Path(__file__).resolve())]
    sub = subprocess.Popen([*me, "--role", "sub", "--port", str(port), "--n", str(n)],
                           stdout=subprocess.PIPE, text=True, start_new_session=True)
    try:
        pub = subprocess.run([*me, "--role", "pub", "--port", str(port), "--n", str(n), "--rates", str(rate_hz)],
                             timeout=120, start_new_session=True)
        out, _ = sub.communicate(timeout=60)
    finally:
        if sub.poll() is None:
            sub.kill()
            sub.wait()
    if pub.returncode != 0 or sub.returncode != 0:
        raise SystemExit(f"bench_hop: a process failed at {rate_hz:g} Hz")
    ages = sorted(json.loads(out)[_WARM_UP:])
    if not ages:
        raise SystemExit(f"bench_hop: no message arrived at {rate_hz:g} Hz")
    return {"rate_hz": rate_hz, "n": len(ages), "p50_ms": round(statistics.median(ages), 3),
            "p90_ms": round(ages[int(0.9 * (len(ages) - 1))], 3)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rates", type=float, nargs="+", default=[20.0, 1000.0], metavar="HZ",
                    help="message rates to measure (default: 20 1000)")
    ap.add_argument("--n", type=int, default=400, help="messages per rate (default: 400)")
    ap.add_argument("--role", choices=("sub", "pub"), help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role == "sub":
        run_subscriber(args.port, args.n)
        return 0
    if args.role == "pub":
        run_publisher(args.port, args.n, args.rates[0])
        return 0
    results = [measure(rate, args.n) for rate in args.rates]
    print(f"{'one Zenoh hop between two processes, idle machine':<52} {'p50 [ms]':>9} {'p90 [ms]':>9}")
    for r in results:
        print(f"{'  at %g Hz' % r['rate_hz']:<52} {r['p50_ms']:>9} {r['p90_ms']:>9}")
    print(json.dumps({"bench": "hop", "results": results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""What one step's messages and maths cost an agent's Python, warm and after a sleep.

An agent sleeps between steps (50 ms at 20 Hz). On this kind of machine its
caches are cold when the next step's messages arrive, and the same code then
runs many times slower than in a tight loop. This prints, for the messages
of a step and for the maths that starts it (the prediction, and the sight
rule over two sightings), the median time of each operation:

- warm: back to back, as a micro-benchmark sees it;
- after a sleep of ``--gap-ms`` (default 50): as an agent in real time sees it.

    python scripts/bench_decode.py              # a table and a final JSON line
    python scripts/bench_decode.py --n 200 --gap-ms 20
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from typing import Callable


from agent.filter import RobotFilter
from agent.models import Pose
from agent.ordering import rank_key, sight_gaps_sigma, unasked_by_sight
from protocol.messages import Belief, BeliefRequest, Estimate, Sensors, decode

_COV = (0.01, 0.001, 0.0, 0.001, 0.02, 0.0, 0.0, 0.0, 0.005)


def operations() -> dict[str, Callable[[], object]]:
    sensors = Sensors("r1", 1.0, 3, 0.2, 0.01, 0.05, (("r2", 3.0, 0.1), ("L1", 4.0, -0.2)), 5.0).encode()
    belief = Belief("r2", 1.0, 3, "r1", 1.0, 1.0, 2.0, 0.3, _COV).encode()
    request = BeliefRequest("r1", 1.0, 3, "r2", 1.5).encode()
    robot = RobotFilter("r1", Pose(1.0, 2.0, 0.3), (0.01, 0.001, 0.0, 0.02, 0.0, 0.005))
    sightings = {"r2": [(3.0, 0.1)], "r3": [(2.0, -1.2)]}

    def sight_rule() -> list[str]:
        key = rank_key("r1", robot.pose.x_m, robot.pose.y_m, 0.0, 0.0)
        gaps = sight_gaps_sigma(key.distance_m, robot.pose, robot.cov, robot.measurement_noise, sightings,
                                "r5", 0.0, 0.0)
        return unasked_by_sight(gaps, 5.0)

    def predict() -> None:
        robot.predict(0.2, 0.1, 0.05)
        robot.cov = (0.01, 0.001, 0.0, 0.02, 0.0, 0.005)  # keep it from growing over thousands of calls

    return {
        "decode Sensors": lambda: decode(sensors),
        "decode BeliefRequest": lambda: decode(request),
        "decode Belief": lambda: decode(belief),
        "build and encode Estimate": lambda: Estimate("r1", 1.0, 3, 1.0, 2.0, 0.3, _COV).encode(),
        "predict (RobotFilter)": predict,
        "rank and sight rule, 2 sightings": sight_rule,
    }


def median_us(op: Callable[[], object], n: int, gap_s: float) -> float:
    times = []
    for _ in range(n):
        if gap_s > 0:
            time.sleep(gap_s)
        t0 = time.perf_counter()
        op()
        times.append(time.perf_counter() - t0)
    return round(statistics.median(times) * 1e6, 1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=100, help="calls after a sleep, per operation (default: 100); warm figures take 1000 or more")
    ap.add_argument("--gap-ms", type=float, default=50.0, help="sleep before each cold call (default: 50, one step at 20 Hz)")
    args = ap.parse_args()
    if args.n < 1 or args.gap_ms <= 0:
        print("bench_decode: --n must be >= 1 and --gap-ms > 0", file=sys.stderr)
        return 1
    results = []
    for name, op in operations().items():
        for _ in range(200):  # warm-up: imports, caches of the interpreter
            op()
        results.append({"op": name, "warm_us": median_us(op, max(args.n, 1000), 0.0),
                        "after_sleep_us": median_us(op, args.n, args.gap_ms / 1e3)})
    print(f"{'one operation, median [us]':<34} {'warm':>8} {f'after {args.gap_ms:g} ms asleep':>22}")
    for r in results:
        print(f"{r['op']:<34} {r['warm_us']:>8} {r['after_sleep_us']:>22}")
    print(json.dumps({"bench": "decode", "gap_ms": args.gap_ms, "results": results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

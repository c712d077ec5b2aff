#!/usr/bin/env python3
"""What the relay rule costs, in process: on the simulated paper scenario, or on a log.

    .venv/bin/python scripts/bench_relay.py [--seeds 5] [--robots 5] [--steps 1000] [--p 0.1,0.2,0.5,1.0]
    .venv/bin/python scripts/bench_relay.py --log ../shared/data/mrclam/MRCLAM_Dataset6 [--until-s 600]

For each p, over ``--seeds`` seeds:

- bytes per detection: the Seen's and the Answer's inputs together, as
  msgpack encodes them ({robot: [first step, [[v, omega, dt] or nil,
  [[target, range, bearing], ...]], ...]}, floats as float64), the
  message's header left out; median, 99th percentile and largest;
- steps held past the checkpoint (the filter states a robot keeps, one a
  step), per robot and step: median and largest;
- CPU time of the whole team's run against C-EKF's on the same seed, run in
  turn: the median ratio. In one process every robot runs the team's filter,
  so a robot's own share is the team's time over N.

With ``--log DIR`` (an MRCLAM log, its first ``--until-s`` seconds, landmarks
as anchors) it measures the rule by time stamp instead, as the agents run it:

- bytes per detection: the Seen and the Answer as the agents send them
  (``agent.relaywire``, ``protocol.messages``), every part and header
  counted; median, 99th percentile and largest; the detections whose
  messages went in parts, and the parts;
- CPU time of the in-process replay against C-EKF's on the same log.

The last line is JSON.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import msgpack
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from agent.relay import Exchange, StepInputs  # noqa: E402
from agent.relaywire import held_to_wire, messages_in_parts  # noqa: E402
from protocol.messages import Answer, Seen  # noqa: E402
from simhub.mrclam import read_log  # noqa: E402
from simhub.replay import ReplayConfig, replay_inputs  # noqa: E402
from swarmloc.eval.replay import run_replay  # noqa: E402
from simhub.config import ScenarioConfig  # noqa: E402
from simhub.scenario import simulate  # noqa: E402
from swarmloc.eval.methods import relay_team, run_method  # noqa: E402


def payload_bytes(sent: dict[str, list[StepInputs]], first: dict[str, int]) -> int:
    """The inputs of one message, msgpack-encoded; ``first``: each robot's first step in it."""
    body = {r: [first[r], [[list(s.odometry) if s.odometry else None, [list(d) for d in s.detections]]
                           for s in more]] for r, more in sent.items()}
    return len(msgpack.packb(body, use_bin_type=True))


def one_seed(config: ScenarioConfig, seed: int) -> dict:
    sc = simulate(config, seed)
    per_detection, lag = [], []
    for step in relay_team(sc):
        sizes = [payload_bytes(message.inputs, message.first_step) for message in step.sent]
        per_detection += [a + b for a, b in zip(sizes[::2], sizes[1::2])]
        for est in step.robots.values():
            est.estimate(step.k)
            lag.append(step.k - est.checkpoint_step)
    cpu = {}
    for m in ("c-ekf", "de-relay"):
        t0 = time.process_time()
        run_method(m, sc)
        cpu[m] = time.process_time() - t0
    return {"bytes": per_detection, "lag": lag, "cpu_s": cpu}


def message_bytes(ex: Exchange) -> tuple[int, int]:
    """The bytes of one detection's Seen and Answer on the wire, every part counted; and the parts
    beyond one per message."""
    cov = (0.01, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.01)  # a belief's numbers: their size, not their values
    stamp_s = ex.place[0]
    held, answered = held_to_wire(ex.held), held_to_wire(ex.answered)

    def seen(part: tuple, more: bool) -> Seen:
        return Seen(ex.observer, stamp_s, ex.target, 2.0, 0.1, 1.0, 2.0, 0.3, cov, False, rule="relay", held=held,
                    relayed=part, more=more)

    def answer(part: tuple, more: bool) -> Answer:
        return Answer(ex.target, stamp_s, ex.observer, "inputs", "none", 1.0, 2.0, 0.3, cov, rule="relay",
                      relayed=part, more=more, held=answered)

    messages = [*messages_in_parts(seen, ex.seen), *messages_in_parts(answer, ex.answer)]
    return sum(len(m.encode()) for m in messages), len(messages) - 2


def log_figures(folder: Path, until_s: float) -> dict:
    log = read_log(folder)
    config = ReplayConfig(anchors="landmarks", until_s=until_s)
    inputs = replay_inputs(log, config)
    sizes: list[int] = []
    parts: list[int] = []

    def measure(ex: Exchange) -> None:
        size, extra = message_bytes(ex)
        sizes.append(size)
        parts.append(extra)

    cpu = {}
    for m in ("c-ekf", "de-relay"):
        t0 = time.process_time()
        run_replay(m, inputs, log.landmarks, config, on_exchange=measure if m == "de-relay" else None)
        cpu[m] = time.process_time() - t0
    a = np.array(sizes)
    return {"log": folder.name, "until_s": until_s, "detections": len(a), "bytes_median": float(np.median(a)),
            "bytes_p99": float(np.percentile(a, 99)), "bytes_max": int(a.max()),
            "in_parts": int(sum(1 for n in parts if n)), "parts_beyond_one": int(sum(parts)),
            "relay_cpu_s": cpu["de-relay"], "c_ekf_cpu_s": cpu["c-ekf"], "cpu_ratio": cpu["de-relay"] / cpu["c-ekf"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", type=Path, help="an MRCLAM log folder: measure the rule by time stamp on it")
    ap.add_argument("--until-s", type=float, default=600.0, help="with --log: the span replayed (default 600 s)")
    ap.add_argument("--seeds", type=int, default=5, help="seeds per p (default 5)")
    ap.add_argument("--robots", type=int, default=5, help="team size N (default 5)")
    ap.add_argument("--steps", type=int, default=1000, help="steps per run (default 1000)")
    ap.add_argument("--p", default="0.1,0.2,0.5,1.0", help="detection probabilities, comma-separated")
    args = ap.parse_args()
    try:
        ps = [float(v) for v in args.p.split(",")]
    except ValueError:
        ps = []
    if not ps or not all(0.0 < p <= 1.0 for p in ps) or args.seeds < 1 or args.robots < 2 or args.steps < 1:
        print("bench_relay: --p takes probabilities in (0, 1], comma-separated; --seeds, --steps at least 1, "
              "--robots at least 2", file=sys.stderr)
        return 1
    if args.log is not None:
        if not args.log.is_dir() or not args.until_s > 0:
            print(f"bench_relay: --log takes an MRCLAM log folder ({args.log} is none) and --until-s a span > 0",
                  file=sys.stderr)
            return 1
        row = log_figures(args.log, args.until_s)
        print(f"{row['log']}, first {args.until_s:g} s, landmarks\n")
        print("| detections | bytes per detection: median / p99 / max | in parts (parts beyond one) | "
              "relay CPU s (5 robots) | C-EKF CPU s | ratio |")
        print("|---|---|---|---|---|---|")
        print(f"| {row['detections']} | {row['bytes_median']:.0f} / {row['bytes_p99']:.0f} / {row['bytes_max']} | "
              f"{row['in_parts']} ({row['parts_beyond_one']}) | {row['relay_cpu_s']:.1f} | {row['c_ekf_cpu_s']:.1f} | "
              f"{row['cpu_ratio']:.0f}x |")
        print(json.dumps(row))
        return 0
    rows = []
    print(f"N = {args.robots}, {args.seeds} seeds, {args.steps} steps\n")
    print("| p | bytes per detection: median / p99 / max | steps past the checkpoint: median / max | "
          "CPU time over C-EKF's (team) | relay CPU s per robot | C-EKF CPU s |")
    print("|---|---|---|---|---|---|")
    for p in ps:
        runs = []
        for seed in range(args.seeds):
            runs.append(one_seed(ScenarioConfig(robots=args.robots, steps=args.steps, p=p), seed))
            print(f"p = {p:g}: seed {seed + 1}/{args.seeds}", file=sys.stderr, flush=True)
        sizes = np.concatenate([r["bytes"] for r in runs])
        lags = np.concatenate([r["lag"] for r in runs])
        ratio = statistics.median(r["cpu_s"]["de-relay"] / r["cpu_s"]["c-ekf"] for r in runs)
        relay_s = statistics.median(r["cpu_s"]["de-relay"] for r in runs)
        c_s = statistics.median(r["cpu_s"]["c-ekf"] for r in runs)
        row = {"p": p, "bytes_median": float(np.median(sizes)), "bytes_p99": float(np.percentile(sizes, 99)),
               "bytes_max": int(sizes.max()), "lag_median": float(np.median(lags)), "lag_max": int(lags.max()),
               "cpu_ratio": ratio, "relay_cpu_s_per_robot": relay_s / args.robots, "c_ekf_cpu_s": c_s}
        rows.append(row)
        print(f"| {p:g} | {row['bytes_median']:.0f} / {row['bytes_p99']:.0f} / {row['bytes_max']} | "
              f"{row['lag_median']:.0f} / {row['lag_max']} | {ratio:.1f}x | {row['relay_cpu_s_per_robot']:.2f} | "
              f"{c_s:.2f} |", flush=True)
    print(json.dumps({"robots": args.robots, "seeds": args.seeds, "rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

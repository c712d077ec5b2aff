#!/usr/bin/env python3
"""Does the viewer keep up? Its lag, how far behind it falls and its CPU, from its own side, at
N = 5 and N = 20, in lockstep and in real time.

    python scripts/bench_viewer.py                      # --rerun save, the four cases
    python scripts/bench_viewer.py --rerun serve --modes realtime
    python scripts/bench_viewer.py --rerun connect --modes realtime   # to a Rerun gRPC server on 9876

Each case is one ``swarmloc swarm --rerun MODE`` run (lockstep: 1500 steps;
real time: ``--realtime-steps``, at the robots' own pace). From the
viewer's report: the lag from the arrival of a step's clock tick to the
logging of each of its estimates (p50, p99), the time a logged row then
waits to be sent to Rerun (p99), the most steps the viewer fell behind the
newest tick, its CPU seconds against the run's wall time, and whether the
recording got every estimate. A JSON line per case. With ``--rerun connect``
a Rerun server stands where a native viewer would listen (127.0.0.1:9876).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from agent.histogram import MAX_S
from protocol.session import free_ports
from swarmloc.viz.web import DEFAULT_RERUN_URL, start_web_viewer, stop

SWARMLOC = str(Path(sys.executable).with_name("swarmloc"))


def ms(value: float | None) -> str:
    """A latency percentile: None lies beyond the histogram's last edge."""
    return f"{value:.0f}" if value is not None else f"over {MAX_S * 1e3:.0f}"


def one(out: Path, robots: int, mode: str, steps: int, rerun: str) -> dict:
    argv = [SWARMLOC, "swarm", "--out", str(out), "--robots", str(robots), "--steps", str(steps), "--seed", "3",
            "--rerun", rerun, "--quiet", f"--{mode}"]
    start = time.monotonic()
    r = subprocess.run(argv, capture_output=True, text=True)
    wall_s = time.monotonic() - start
    viewer = json.loads((out / "viewer.json").read_text())
    return {"robots": robots, "mode": mode, "steps": steps, "rerun": rerun, "exit": r.returncode,
            "wall_s": round(wall_s, 1), "estimates": viewer["logged_estimates"], "expected": robots * steps,
            "lag_p50_ms": viewer["lag_ms"]["p50"], "lag_p99_ms": viewer["lag_ms"]["p99"],
            "hold_p99_ms": viewer["hold_ms"]["p99"], "max_steps_behind": viewer["max_steps_behind"],
            "viewer_cpu_s": round(viewer["cpu_s"], 1), "viewer_wall_s": round(viewer["wall_s"], 1)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rerun", choices=["save", "serve", "connect"], default="save")
    ap.add_argument("--robots", default="5,20", help="comma-separated team sizes (default: 5,20)")
    ap.add_argument("--modes", default="lockstep,realtime", help="comma-separated (default: lockstep,realtime)")
    ap.add_argument("--lockstep-steps", type=int, default=1500)
    ap.add_argument("--realtime-steps", type=int, default=600)
    args = ap.parse_args()
    print("| N | mode | steps | exit | wall [s] | estimates recorded | lag p50 / p99 [ms] | sent after p99 [ms] "
          "| most steps behind | viewer CPU [s] |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    receiver = None
    if args.rerun == "connect":  # what a native `rerun` listens with: a gRPC server on 9876
        port = int(DEFAULT_RERUN_URL.rsplit(":", 1)[1].split("/")[0])
        receiver = start_web_viewer(["--port", str(port), "--web-viewer-port", str(free_ports(1)[0])], [port])
    try:
        rows = cases(args)
    finally:
        if receiver is not None:
            stop(receiver)
    for row in rows:
        print(json.dumps(row))
    return 0 if all(r["exit"] == 0 and r["estimates"] == r["expected"] for r in rows) else 1


def cases(args: argparse.Namespace) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for robots in (int(n) for n in args.robots.split(",")):
            for mode in args.modes.split(","):
                steps = args.lockstep_steps if mode == "lockstep" else args.realtime_steps
                row = one(Path(tmp) / f"{robots}-{mode}", robots, mode, steps, args.rerun)
                rows.append(row)
                print(f"| {robots} | {mode} | {steps} | {row['exit']} | {row['wall_s']} | {row['estimates']} of "
                      f"{row['expected']} | {ms(row['lag_p50_ms'])} / {ms(row['lag_p99_ms'])} | {ms(row['hold_p99_ms'])} | "
                      f"{row['max_steps_behind']} | {row['viewer_cpu_s']} |", flush=True)
    return rows


if __name__ == "__main__":
    raise SystemExit(main())

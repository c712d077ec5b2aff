#!/usr/bin/env python3
"""Whole-process timings of a full MRCLAM replay: in process, and through
the distributed runtime as fast as it goes (lockstep).

    .venv/bin/python scripts/bench_replay.py [--log DIR] [--repeat 3]

Each round runs, one after the other:
- ``swarmloc sim --source mrclam:DIR --methods de-ekf --no-plots``
- the same with its plots
- ``swarmloc swarm --source mrclam:DIR --anchors landmarks --lockstep``
and prints each command's median wall time over the rounds, and the
replay's own time as the simhub reports it.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_LOG = ROOT.parent / "shared" / "data" / "mrclam" / "MRCLAM_Dataset6"
SWARMLOC = str(Path(sys.executable).with_name("swarmloc"))


def timed(argv: list[str]) -> float:
    start = time.monotonic()
    run = subprocess.run(argv, capture_output=True, text=True, timeout=900)
    if run.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed:\n{run.stderr[-2000:]}")
    return time.monotonic() - start


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", type=Path, default=DEFAULT_LOG)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    source = f"mrclam:{args.log}"
    names = ("in process, no plots", "in process, with plots", "distributed, lockstep")
    times: dict[str, list[float]] = {n: [] for n in names}
    replay_s: list[float] = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        for k in range(args.repeat):
            times[names[0]].append(timed([SWARMLOC, "sim", "--source", source, "--methods", "de-ekf", "--no-plots",
                                          "--quiet", "--force", "--out", str(out / "a")]))
            times[names[1]].append(timed([SWARMLOC, "sim", "--source", source, "--methods", "de-ekf", "--quiet",
                                          "--force", "--out", str(out / "b")]))
            times[names[2]].append(timed([SWARMLOC, "swarm", "--source", source, "--anchors", "landmarks",
                                          "--lockstep", "--quiet", "--force", "--out", str(out / "c")]))
            replay_s.append(json.loads((out / "c" / "simhub.json").read_text())["wall_s"])
            print(f"round {k + 1}: " + ", ".join(f"{n} {times[n][-1]:.1f} s" for n in names), flush=True)
    print(f"\nmedians over {args.repeat} rounds ({args.log.name}, the whole log):")
    for n in names:
        print(f"  {n:24s} {statistics.median(times[n]):6.1f} s (whole process)")
    print(f"  {'replay alone (simhub)':24s} {statistics.median(replay_s):6.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

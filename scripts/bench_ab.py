#!/usr/bin/env python3
"""Two source trees of swarmloc, side by side: the runtime figures users feel.

Runs the real `swarmloc swarm` command from tree A and from tree B in turn
(A B A B ...), so that both see the same machine, and prints the median of
each figure per tree:

- lockstep, N = 5, 1000 steps, p = 0.5: the whole command's wall time;
- real time at 20 Hz, N = 5, p = 0.5: detection-to-corrected-estimate
  latency p50 and p99 (as the agents measure it), and CPU per agent;
- real time, N = 20 as peers and N = 50 through the router, about two
  detections per robot and step: late steps and CPU per agent.

A tree is a checkout of the repository, e.g. an older commit:

    git worktree add /tmp/swarmloc-old <commit>
    python scripts/bench_ab.py --a /tmp/swarmloc-old --b . --repeat 3

Both run with this environment's Python and packages, with the tree first on
PYTHONPATH. The last line is JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SWARMLOC = str(Path(sys.executable).with_name("swarmloc"))


def swarm(tree: Path, out: Path, *args: str) -> tuple[float, dict]:
    env = {**os.environ, "PYTHONPATH": str(tree.resolve())}
    t0 = time.perf_counter()
    r = subprocess.run([SWARMLOC, "swarm", "--out", str(out), "--quiet", "--force", *args],
                       capture_output=True, text=True, env=env, cwd=tree, timeout=1800)
    wall = time.perf_counter() - t0
    summary_path = out / "summary.json"
    # A run that finished but reports failures (exit 1, e.g. estimates lost at the end) still has its figures.
    if r.returncode not in (0, 1) or not summary_path.is_file():
        raise SystemExit(f"bench_ab: {tree}: swarm {' '.join(args)} failed ({r.returncode}):\n{r.stderr[-2000:]}")
    return wall, json.loads(summary_path.read_text())


def cpu_pct_per_agent(summary: dict) -> float:
    reps = [a for a in summary["agents"].values() if a]
    return 100 * statistics.mean(a["cpu_s"] / a["wall_s"] for a in reps)


def realtime_args(n: int, steps: int) -> tuple[str, ...]:
    p = round(min(1.0, 2.0 / (n - 1)), 4)  # about 2 detections per robot and step at every size
    return ("--robots", str(n), "--steps", str(steps), "--seed", "1", "--p", str(p), "--realtime",
            *(("--router",) if n >= 50 else ()))


def figures_of(tree: Path, tmp: Path, steps: int) -> dict[str, float]:
    out: dict[str, float] = {}
    wall, _ = swarm(tree, tmp / "lock", "--robots", "5", "--steps", "1000", "--seed", "3", "--p", "0.5", "--lockstep")
    out["lockstep_n5_wall_s"] = wall
    _, s = swarm(tree, tmp / "rt5", "--robots", "5", "--steps", str(steps), "--seed", "1", "--p", "0.5", "--realtime")
    lat = s["transport"]["latency_ms"]
    out["n5_latency_p50_ms"], out["n5_latency_p99_ms"] = lat["p50"], lat["p99"]
    out["n5_cpu_pct_per_agent"] = cpu_pct_per_agent(s)
    for n in (20, 50):
        _, s = swarm(tree, tmp / f"rt{n}", *realtime_args(n, steps))
        out[f"n{n}_late_steps_pct"] = 100 * (s["transport"]["late_steps"] or 0) / steps
        out[f"n{n}_cpu_pct_per_agent"] = cpu_pct_per_agent(s)
        out[f"n{n}_missing_estimates"] = s["transport"]["missing_estimates"]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--a", type=Path, required=True, help="tree A (e.g. the older commit)")
    ap.add_argument("--b", type=Path, required=True, help="tree B (e.g. this checkout)")
    ap.add_argument("--repeat", type=int, default=3, help="rounds of A then B (default: 3)")
    ap.add_argument("--realtime-steps", type=int, default=400, help="steps of each real-time run (default: 400, 20 s)")
    args = ap.parse_args()
    for tree in (args.a, args.b):
        if not (tree / "swarmloc" / "cli.py").is_file():
            print(f"bench_ab: {tree} is not a swarmloc tree (no swarmloc/cli.py)", file=sys.stderr)
            return 1
    if args.repeat < 1 or args.realtime_steps < 10:
        print("bench_ab: --repeat must be >= 1 and --realtime-steps >= 10", file=sys.stderr)
        return 1
    tmp = Path(tempfile.mkdtemp(prefix="bench-ab-"))
    runs: dict[str, list[dict[str, float]]] = {"A": [], "B": []}
    for i in range(args.repeat):
        for name, tree in (("A", args.a), ("B", args.b)):
            runs[name].append(figures_of(tree, tmp / name, args.realtime_steps))
            print(f"round {i + 1}/{args.repeat}, tree {name}: "
                  + ", ".join(f"{k} {v:.3g}" for k, v in runs[name][-1].items()), file=sys.stderr, flush=True)
    keys = list(runs["A"][0])
    medians = {name: {k: statistics.median(r[k] for r in rs) for k in keys} for name, rs in runs.items()}
    print(f"machine: {os.cpu_count()} cores, python {sys.version.split()[0]}; A = {args.a}, B = {args.b}; "
          f"medians of {args.repeat} alternating rounds")
    print(f"{'figure':<34} {'A':>10} {'B':>10} {'B / A':>8}")
    for k in keys:
        a, b = medians["A"][k], medians["B"][k]
        ratio = f"{b / a:.2f}" if a else "-"
        print(f"{k:<34} {a:>10.3g} {b:>10.3g} {ratio:>8}")
    print(json.dumps({"bench": "ab", "a": str(args.a), "b": str(args.b), "repeat": args.repeat,
                      "medians": medians, "runs": runs}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

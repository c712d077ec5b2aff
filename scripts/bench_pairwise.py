#!/usr/bin/env python3
"""The pairwise rule across processes: the simulated scenario on time-stamped
agents (``swarmloc swarm --fusion pairwise``), in lockstep and in real time.

    python scripts/bench_pairwise.py --seeds 3

For each p (0.2, 0.5), mode (lockstep; real time at the wall clock's speed)
and seed: ``swarmloc swarm --fusion pairwise --robots 5 --steps 1000 --p P
--seed S [--realtime]``. Prints, per p and mode, the median over seeds of the
mean position error and ANEES, the detections fused, those answered none by
a busy teammate (``refused_exchanging``), skipped at the deadline, or fused
after the target had moved on (``corrected_late``), and the pair updates
whose factors disagreed; then the fused count in real time over lockstep's.
A run that did not exit 0, or scored nothing, is counted as failed and left
out of the medians. The last line is JSON.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

SWARMLOC = str(Path(sys.executable).with_name("swarmloc"))
P_VALUES = (0.2, 0.5)
MODES = {"lockstep": ("--lockstep",), "realtime": ("--realtime",)}
COUNTS = ("fused", "refused_exchanging", "skipped_timeout", "corrected_late", "factors_disagreed")


# A run takes under a minute here; one that takes ten is stuck.
RUN_TIMEOUT_S = 600


def one(out: Path, p: float, mode: str, seed: int) -> dict | None:
    """One run's figures, or None if it failed or scored nothing."""
    try:
        r = subprocess.run([SWARMLOC, "swarm", "--fusion", "pairwise", "--out", str(out), "--robots", "5",
                            "--steps", "1000", "--p", repr(p), "--seed", str(seed), "--quiet", *MODES[mode]],
                           capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
        summary = json.loads((out / "summary.json").read_text())
    except (subprocess.TimeoutExpired, OSError, ValueError):
        return None
    m = summary["methods"]["de-pairwise"]
    if r.returncode != 0 or m["pos_mean_err_m"] is None:
        return None
    return {"error_m": m["pos_mean_err_m"], "anees": m["anees"], **{k: summary["agents"][k] for k in COUNTS}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=3, help="seeds per p and mode (default: 3)")
    args = ap.parse_args()
    if args.seeds < 1:
        print("bench_pairwise: --seeds must be >= 1", file=sys.stderr)
        return 1
    rows: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for p in P_VALUES:
            for mode in MODES:
                results = [one(Path(tmp) / f"{p}-{mode}-{s}", p, mode, s) for s in range(args.seeds)]
                runs = [r for r in results if r is not None]
                if not runs:
                    print(f"bench_pairwise: every run at p = {p:g}, {mode} failed", file=sys.stderr)
                    return 1
                med = {k: statistics.median(r[k] for r in runs) for k in ("error_m", "anees", *COUNTS)}
                row = rows[f"p={p:g} {mode}"] = med | {"failed_runs": len(results) - len(runs)}
                print(f"p = {p:g}, {mode:8s}: error {med['error_m']:.4f} m, ANEES {med['anees']:.1f}, "
                      f"fused {med['fused']:.0f}, answered none {med['refused_exchanging']:.0f}, skipped at the "
                      f"deadline {med['skipped_timeout']:.0f}, late {med['corrected_late']:.0f}, factors "
                      f"disagreed {med['factors_disagreed']:.0f} (medians of {args.seeds}); runs failed: "
                      f"{row['failed_runs']}", flush=True)
            ratio = rows[f"p={p:g} realtime"]["fused"] / rows[f"p={p:g} lockstep"]["fused"]
            rows[f"p={p:g} realtime"]["fused_over_lockstep"] = ratio
            print(f"p = {p:g}: real time fuses {ratio:.1%} of what lockstep fuses", flush=True)
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

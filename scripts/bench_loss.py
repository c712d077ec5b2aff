#!/usr/bin/env python3
"""Accuracy against message loss: a real-time swarm whose agents drop a
fraction of the messages they send each other (``--inject-loss``).

    python scripts/bench_loss.py --seeds 3

For each loss (0, 10, 30, 50 %) and seed: ``swarmloc swarm --robots 5
--steps 1000 --p 0.5 --realtime --speed 2 --inject-loss L --seed S``.
Prints, per loss, the median over seeds of DE-EKF's mean position error and
ANEES, the fused and skipped-at-deadline detections per run, and whether any
run lost an estimate or stalled (exit code other than 0). The last line is JSON.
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
LOSSES = (0.0, 0.1, 0.3, 0.5)


def one(out: Path, loss: float, seed: int) -> dict:
    r = subprocess.run([SWARMLOC, "swarm", "--out", str(out), "--robots", "5", "--steps", "1000", "--p", "0.5",
                        "--realtime", "--speed", "2", "--inject-loss", repr(loss), "--seed", str(seed), "--quiet"],
                       capture_output=True, text=True)
    summary = json.loads((out / "summary.json").read_text())
    m = summary["methods"]["de-ekf"]
    agents = [json.loads(p.read_text()) for p in sorted((out / "agents").glob("*.json"))
              if not p.name.endswith(".status.json")]
    return {"exit": r.returncode, "error_m": m["pos_mean_err_m"], "anees": m["anees"],
            "fused": sum(a["fused"] for a in agents), "skipped_timeout": sum(a["skipped_timeout"] for a in agents),
            "dropped": sum(a.get("injected_faults", {}).get("dropped", 0) for a in agents)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=3, help="seeds per loss (default: 3)")
    args = ap.parse_args()
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for loss in LOSSES:
            runs = [one(Path(tmp) / f"{loss}-{s}", loss, s) for s in range(args.seeds)]
            med = {k: statistics.median(r[k] for r in runs) for k in ("error_m", "anees", "fused", "skipped_timeout",
                                                                        "dropped")}
            rows[f"{loss:g}"] = med | {"failed_runs": sum(r["exit"] != 0 for r in runs)}
            print(f"loss {loss:4.0%}: error {med['error_m']:.4f} m, ANEES {med['anees']:.1f}, fused {med['fused']:.0f}, "
                  f"skipped at the deadline {med['skipped_timeout']:.0f}, dropped {med['dropped']:.0f} "
                  f"(medians of {args.seeds}); runs failed: {rows[f'{loss:g}']['failed_runs']}", flush=True)
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

#!/usr/bin/env python3
"""The cost of security: the same lockstep run with mutual TLS and access
control (the default) and with ``--insecure``, alternating.

    python scripts/bench_tls.py --repeat 5

Runs ``swarmloc swarm --robots 5 --steps 1000 --p 0.5 --lockstep`` as a peer
mesh and through a router, secure and insecure in turn (S I S I ...), and
prints for each the median whole-command wall time, the ratio of the
medians, and whether the estimates were the same. The last line is JSON.
"""

from __future__ import annotations

import argparse
import filecmp
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SWARMLOC = str(Path(sys.executable).with_name("swarmloc"))
RUN = ("--robots", "5", "--steps", "1000", "--p", "0.5", "--seed", "3", "--lockstep", "--quiet")


def run_once(out: Path, *extra: str) -> float:
    t0 = time.perf_counter()
    r = subprocess.run([SWARMLOC, "swarm", "--out", str(out), "--force", *RUN, *extra], capture_output=True, text=True)
    wall_s = time.perf_counter() - t0
    if r.returncode != 0:
        sys.exit(f"bench_tls: {' '.join(extra) or 'secure'} run failed: {r.stderr.strip().splitlines()[-1:]}")
    return wall_s


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=5, help="runs of each variant (default: 5)")
    args = ap.parse_args()
    figures: dict[str, dict[str, float | bool]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for topology, flags in (("peer mesh", ()), ("router", ("--router",))):
            times: dict[str, list[float]] = {"secure": [], "insecure": []}
            for i in range(args.repeat):
                for variant in ("secure", "insecure"):
                    extra = (*flags, *(("--insecure",) if variant == "insecure" else ()))
                    times[variant].append(run_once(Path(tmp) / variant, *extra))
                    print(f"  {topology} {variant} #{i + 1}: {times[variant][-1]:.2f} s", file=sys.stderr)
            same = filecmp.cmp(Path(tmp) / "secure" / "estimates" / "de-ekf.csv",
                               Path(tmp) / "insecure" / "estimates" / "de-ekf.csv", shallow=False)
            s, n = statistics.median(times["secure"]), statistics.median(times["insecure"])
            figures[topology] = {"secure_s": round(s, 3), "insecure_s": round(n, 3), "ratio": round(s / n, 3),
                                 "same_estimates": same}
            print(f"{topology}: secure {s:.2f} s, insecure {n:.2f} s (medians of {args.repeat}), "
                  f"ratio {s / n:.3f}; estimates {'identical' if same else 'DIFFER'}")
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

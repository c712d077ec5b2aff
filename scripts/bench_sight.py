#!/usr/bin/env python3
"""How safe is asking no belief of a teammate seen to rank after us?

An observer skips a detection unasked when its own detection places the
target farther from the anchor than itself by more than
``sight_margin_sigma`` standard deviations (``agent.ordering``): the target
would refuse it. This runs the in-process DE-EKF over seeds and values of p
and reports, for detections of moving teammates by moving robots:

- how many the order allows (granted) and refuses;
- the share of refusals that are seen coming, so never asked;
- the largest gap, in standard deviations, of any granted detection: a
  granted detection beyond the margin would be lost;
- granted detections lost to the rule. The exit code is 2 if any is lost.

    python scripts/bench_sight.py                    # 20 seeds x p in {0.2, 0.5, 1.0}, 1000 steps
    python scripts/bench_sight.py --seeds 5 --steps 300
    python scripts/bench_sight.py --margin 1         # a margin too small: grants are lost
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys


from agent.ordering import may_fuse
from simhub.config import ScenarioConfig
from simhub.scenario import simulate
from swarmloc.eval.methods import FusionEvent, run_de_ekf


def sight_figures(p: float, seeds: int, steps: int, margin_sigma: float) -> dict[str, float | None]:
    granted = refused = refused_unasked = lost = 0
    max_granted_gap = float("-inf")
    for seed in range(1, seeds + 1):
        scenario = simulate(dataclasses.replace(ScenarioConfig(), steps=steps, p=p, sight_margin_sigma=margin_sigma), seed)
        still = {s.tick.step: s.tick.stationary for s in scenario.steps}
        events: list[FusionEvent] = []
        run_de_ekf(scenario, trace=events.append)
        for e in events:
            if e.observer == still[e.step] or e.target == still[e.step]:
                continue
            if may_fuse(e.observer_key, e.target_key, False):
                granted += 1
                lost += e.unasked_by_sight
                max_granted_gap = max(max_granted_gap, e.gap_sigma)
            else:
                refused += 1
                refused_unasked += e.unasked_by_sight
    return {"p": p, "seeds": seeds, "steps": steps, "granted": granted, "refused": refused,
            "refused_unasked_pct": round(100.0 * refused_unasked / max(refused, 1), 1),
            "max_granted_gap_sigma": round(max_granted_gap, 2) if granted else None, "granted_lost": lost}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=20, help="seeds 1..N per value of p (default: 20)")
    ap.add_argument("--steps", type=int, default=1000, help="steps per run (default: 1000, the paper's)")
    ap.add_argument("--p", type=float, nargs="+", default=[0.2, 0.5, 1.0], help="detection probabilities (default: 0.2 0.5 1.0)")
    ap.add_argument("--margin", type=float, default=ScenarioConfig().sight_margin_sigma, metavar="SIGMA",
                    help=f"sight_margin_sigma to judge (default: {ScenarioConfig().sight_margin_sigma:g}, the default of the runs)")
    args = ap.parse_args()
    if args.seeds < 1 or args.steps < 1 or not all(0.0 < p <= 1.0 for p in args.p) or not args.margin > 0:
        print("bench_sight: --seeds and --steps must be >= 1, each --p in (0, 1], and --margin > 0", file=sys.stderr)
        return 1
    margin = args.margin
    rows = []
    for p in args.p:
        rows.append(sight_figures(p, args.seeds, args.steps, margin))
        print(f"p = {p:g} done", file=sys.stderr, flush=True)
    print(f"detections of moving teammates, {args.seeds} seeds x {args.steps} steps; margin {margin:g} std")
    print(f"{'p':>5} {'granted':>9} {'refused':>9} {'refusals unasked':>17} {'max gap of a grant [std]':>25} {'grants lost':>12}")
    for r in rows:
        print(f"{r['p']:>5g} {r['granted']:>9} {r['refused']:>9} {r['refused_unasked_pct']:>16}% "
              f"{str(r['max_granted_gap_sigma']):>25} {r['granted_lost']:>12}")
    print(json.dumps({"bench": "sight", "margin_sigma": margin, "results": rows}))
    return 0 if all(r["granted_lost"] == 0 for r in rows) else 2


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""How each fusion rule compares with the paper's DE-EKF and the centralized
C-EKF, in process, on the simulated paper scenario.

    .venv/bin/python scripts/fusion_study.py [--seeds 100] [--variant-seeds 20] [--p 0.1,0.2,0.5,1.0]
        [--out runs/fusion-study]

Three parts, each printed as a markdown table (error ratio to C-EKF of the
same seeds, mean position error, pooled position RMSE, ANEES):

- the sweep: p in {0.1, 0.2, 0.5, 1.0} (or ``--p``), ``--seeds`` seeds;
- the order: each rule with and without the near-to-far order, at p = 0.2
  (if the sweep holds it);
- the variants, at p = 0.2 and ``--variant-seeds`` seeds (0: none): N = 10,
  N = 20, odometry noise x5, 4000 steps, sensor range 3 m with a 120 deg view.

Writes ``study.json`` and the plots ``error_vs_p.png`` (error and ANEES
against p, with the consistency band) and ``nees_over_time.png`` (the
pairwise, split-CI and relay rules beside DE-EKF and C-EKF, p = 0.2) under ``--out``.
The figures in docs/benchmarks.md and the README come from this script.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from simhub.config import ScenarioConfig  # noqa: E402
from swarmloc.eval.catalog import label_of  # noqa: E402
from swarmloc.eval.evaluate import aggregate, run_seeds  # noqa: E402
from swarmloc.eval.metrics import anees_bounds  # noqa: E402
from swarmloc.eval.plots import plot_error_vs_p, plot_nees_over_time  # noqa: E402

SWEEP_P = (0.1, 0.2, 0.5, 1.0)
SWEEP_METHODS = ("de-ekf", "de-ci-unordered", "de-split-ci-unordered", "de-pairwise", "de-relay", "c-ekf")
ORDER_METHODS = ("de-ekf", "de-ekf-unordered", "de-ci", "de-ci-unordered", "de-split-ci", "de-split-ci-unordered",
                 "de-pairwise", "de-pairwise-ordered", "de-relay", "c-ekf")
VARIANTS = {
    "N = 10": {"robots": 10},
    "N = 20": {"robots": 20},
    "odometry noise x5": {"sigma_v_mps": 5 * ScenarioConfig().sigma_v_mps,
                          "sigma_omega_radps": 5 * ScenarioConfig().sigma_omega_radps},
    "4000 steps": {"steps": 4000},
    "range 3 m, 120 deg view": {"max_range_m": 3.0, "fov_deg": 120.0},
}
# Left out of a variant: the relay rule at N = 20, where each of the 20 robots runs the team's 60-state filter
# in the one process: minutes a seed, against seconds for C-EKF.
VARIANT_SKIP = {"N = 20": ("de-relay",)}
KEYS = ("pos_mean_err_m", "pos_rmse_m", "anees")


def _rows(agg: dict, methods: tuple[str, ...]) -> dict[str, dict[str, float]]:
    ref = agg["c-ekf"]["pos_mean_err_m"]
    return {m: {k: agg[m][k] for k in KEYS} | {"ratio_to_c_ekf": agg[m]["pos_mean_err_m"] / ref} for m in methods}


def _table(title: str, rows: dict[str, dict[str, dict[str, float]]]) -> str:
    cols = list(rows)
    methods = list(next(iter(rows.values())))
    out = [f"\n{title}\n", "| method | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for m in methods:
        cells = [f"{r[m]['ratio_to_c_ekf']:.2f}x, {r[m]['pos_mean_err_m']:.4f} / {r[m]['pos_rmse_m']:.4f} m, "
                 f"{r[m]['anees']:.2f}" if m in r else "not run" for r in (rows[c] for c in cols)]
        out.append(f"| {label_of(m)} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=100, help="seeds of the p sweep and the order table (default 100)")
    ap.add_argument("--variant-seeds", type=int, default=20, help="seeds of each variant (default 20; 0: none)")
    ap.add_argument("--p", default=",".join(f"{p:g}" for p in SWEEP_P),
                    help="detection probabilities of the sweep, comma-separated (default 0.1,0.2,0.5,1.0)")
    ap.add_argument("--jobs", type=int, default=0, help="worker processes (default: one per core)")
    ap.add_argument("--out", type=Path, default=Path("runs/fusion-study"), help="folder for study.json and plots")
    args = ap.parse_args()
    try:
        sweep_p = tuple(float(v) for v in args.p.split(","))
    except ValueError:
        sweep_p = ()
    if not sweep_p or not all(0.0 < p <= 1.0 for p in sweep_p) or args.seeds < 1 or args.variant_seeds < 0:
        print("fusion_study: --p takes probabilities in (0, 1], comma-separated; --seeds is at least 1, "
              "--variant-seeds at least 0", file=sys.stderr)
        return 1
    args.out.mkdir(parents=True, exist_ok=True)
    study: dict = {"seeds": args.seeds, "variant_seeds": args.variant_seeds, "sweep": [], "order": {}, "variants": {}}
    seeds = list(range(args.seeds))
    started = time.monotonic()

    def say(text: str) -> None:
        print(f"[{time.monotonic() - started:6.0f} s] {text}", file=sys.stderr, flush=True)

    sweep_tables: dict[str, dict] = {}
    for p in sweep_p:
        methods = ORDER_METHODS if p == 0.2 else SWEEP_METHODS
        results = run_seeds(ScenarioConfig(p=p), seeds, methods, args.jobs, keep_states=False)
        agg = aggregate(results, methods)
        study["sweep"].append({"p": p, "methods": {m: agg[m] for m in SWEEP_METHODS}})
        sweep_tables[f"p = {p:g}"] = _rows(agg, SWEEP_METHODS)
        if p == 0.2:
            study["order"] = _rows(agg, ORDER_METHODS)
            plot_nees_over_time(args.out / "nees_over_time.png", results,
                                ("de-ekf", "de-split-ci-unordered", "de-pairwise", "de-relay", "c-ekf"),
                                anees_bounds(len(results)))
        say(f"p = {p:g} done")
    plot_error_vs_p(args.out / "error_vs_p.png", study["sweep"], args.seeds)
    print(_table(f"Paper scenario, {args.seeds} seeds: error ratio to C-EKF, mean / RMSE position error, ANEES",
                 sweep_tables))
    if study["order"]:
        print(_table(f"The order, p = 0.2, {args.seeds} seeds", {"p = 0.2": study["order"]}))
    variant_tables: dict[str, dict] = {}
    vseeds = list(range(args.variant_seeds))
    for name, change in VARIANTS.items() if vseeds else ():
        config = dataclasses.replace(ScenarioConfig(), **change)
        methods = tuple(m for m in SWEEP_METHODS if m not in VARIANT_SKIP.get(name, ()))
        agg = aggregate(run_seeds(config, vseeds, methods, args.jobs, keep_states=False), methods)
        variant_tables[name] = study["variants"][name] = _rows(agg, methods)
        say(f"variant {name} done")
    if variant_tables:
        print(_table(f"Variants, p = 0.2, {args.variant_seeds} seeds", variant_tables))
    for row in study["sweep"]:
        for m in row["methods"].values():
            m.pop("per_robot", None)
    (args.out / "study.json").write_text(json.dumps(study, indent=1, default=float))
    say(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""The accuracy table of a real MRCLAM log: every method and anchor policy,
over the first 600 s and over the whole log, in process.

    .venv/bin/python scripts/mrclam_table.py [--log DIR] [--blind robot2,robot4] [--filter-config FILE.json]

Prints a markdown table: mean position error, pooled position RMSE, yaw
RMSE, ANEES and the number of measurements gated, per method and policy.
The same figures come from ``swarmloc sim --source mrclam:DIR --anchors P``
(with its ``--filter-config``, such as the one ``swarmloc calibrate`` writes).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from simhub.mrclam import read_log  # noqa: E402
from simhub.replay import ReplayConfig, read_filter_settings, replay_inputs  # noqa: E402
from swarmloc.eval.catalog import label_of  # noqa: E402
from swarmloc.eval.logrun import truth_on_grid  # noqa: E402
from swarmloc.eval.metrics import Errors, errors, summarize  # noqa: E402
from swarmloc.eval.replay import run_replay  # noqa: E402

DEFAULT_LOG = ROOT.parent / "shared" / "data" / "mrclam" / "MRCLAM_Dataset6"
ROWS = (("dr", "landmarks"), ("l-ekf", "landmarks"), ("de-ekf", "landmarks"), ("de-ekf", "stationary"),
        ("de-ekf", "schedule"), ("de-ekf", "none"), ("de-ci", "landmarks"), ("de-split-ci", "landmarks"),
        ("de-pairwise", "landmarks"), ("de-relay", "landmarks"), ("c-ekf", "landmarks"))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", type=Path, default=DEFAULT_LOG, help="an MRCLAM log folder (default: Dataset 6)")
    ap.add_argument("--blind", default="", help="robots whose landmark detections are withheld, comma-separated")
    ap.add_argument("--spans", default="600,0", help="replay spans in s, 0 for the whole log (default: 600,0)")
    ap.add_argument("--filter-config", type=Path, help="a JSON file of filter settings, as swarmloc sim takes")
    args = ap.parse_args()
    settings = read_filter_settings(args.filter_config) if args.filter_config else {}
    log = read_log(args.log)
    blind = tuple(r for r in args.blind.split(",") if r)
    print(f"{args.log.name}; blind: {', '.join(blind) or 'none'}; settings: {settings or 'the defaults'}\n")
    header = "| method | anchors | span | mean position error [m] | position RMSE [m] | yaw RMSE [rad] | ANEES | gated |"
    if blind:
        header += " blind robots' mean error [m] | others' [m] |"
    print(header)
    print("|" + "---|" * (header.count("|") - 1))
    for span in (float(s) for s in args.spans.split(",")):
        for method, anchors in ROWS:
            config = ReplayConfig(anchors=anchors, until_s=span or None, blind=blind, **settings)
            inputs = replay_inputs(log, config)
            run = run_replay(method, inputs, log.landmarks, config)
            err = errors(run.states, truth_on_grid(log, run.team, run.stamps_s))
            s = summarize(err)
            where = f"first {span:g} s" if span else f"all {inputs.end_s:.0f} s"
            policy = anchors if method.startswith("de-") else ("landmarks" if method != "dr" else "-")
            line = (f"| {label_of(method)} | {policy} | {where} | {s['pos_mean_err_m']:.3f} | {s['pos_rmse_m']:.3f} | "
                    f"{s['yaw_rmse_rad']:.3f} | {s['anees']:.1f} | {sum(run.counts.gated.values())} |")
            if blind:
                cols = [i for i, r in enumerate(run.team) if r in blind]
                rest = [i for i, r in enumerate(run.team) if r not in blind]
                pick = lambda idx: summarize(Errors(*(a[:, idx] for a in err)))["pos_mean_err_m"]  # noqa: E731
                line += f" {pick(cols):.3f} | {pick(rest):.3f} |"
            print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

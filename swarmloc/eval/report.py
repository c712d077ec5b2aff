"""The run folder: config, summary, CSV files and a markdown table."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from swarmloc.eval.catalog import label_of
from swarmloc.eval.evaluate import SeedResult
from swarmloc.eval.methods import STATE_COLUMNS


def _fmt(v: float) -> str:
    return repr(float(v))


def clear_outputs(out: Path, names: Sequence[str]) -> None:
    """Remove a run's known outputs, so a reused folder holds one run only."""
    for name in names:
        path = out / name
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()


def write_json(path: Path, data: Any) -> None:
    path.write_text(json.dumps(data, indent=2, sort_keys=False) + "\n")


def write_estimates(path: Path, results: Sequence[SeedResult], method: str) -> None:
    """One row per seed, step and robot: the estimate after that step."""
    header = ("seed", "step", "stamp_s", "robot") + STATE_COLUMNS
    with path.open("w") as f:
        f.write(",".join(header) + "\n")
        for r in results:
            states = r.methods[method].states
            assert states is not None
            for k, stamp in enumerate(r.stamps_s):
                head = f"{r.seed},{k},{_fmt(stamp)},"
                for i, rid in enumerate(r.team):
                    f.write(head + rid + "," + ",".join(map(_fmt, states[k, i])) + "\n")


def write_truth(path: Path, results: Sequence[SeedResult]) -> None:
    with path.open("w") as f:
        f.write("seed,step,stamp_s,robot,x_m,y_m,yaw_rad\n")
        for r in results:
            assert r.truth is not None
            for k, stamp in enumerate(r.stamps_s):
                for i, rid in enumerate(r.team):
                    x, y, t = r.truth[k, i]
                    f.write(f"{r.seed},{k},{_fmt(stamp)},{rid},{_fmt(x)},{_fmt(y)},{_fmt(t)}\n")


def write_errors(path: Path, results: Sequence[SeedResult], method: str) -> None:
    """Per-step errors: one row per seed, step and robot."""
    with path.open("w") as f:
        f.write("seed,step,stamp_s,robot,pos_err_m,yaw_err_rad,nees\n")
        for r in results:
            e = r.methods[method].errors
            for k, stamp in enumerate(r.stamps_s):
                for i, rid in enumerate(r.team):
                    f.write(
                        f"{r.seed},{k},{stamp:.6f},{rid},{e.pos_err_m[k, i]:.9g},"
                        f"{e.yaw_err_rad[k, i]:.9g},{e.nees[k, i]:.9g}\n"
                    )


def _num(v: float | None, fmt: str) -> str:
    return "n/a" if v is None else format(v, fmt)


def markdown_table(methods: dict[str, dict], n_seeds: int) -> str:
    lines = [
        f"Pooled over every step, robot and {n_seeds} seed(s); counts are per seed. "
        "Mean position error is what the paper calls RMSE.",
        "",
        "| method | mean position error [m] | position RMSE [m] | yaw RMSE [rad] | ANEES (consistent: 3) | fused | gated | skipped |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for m, s in methods.items():
        lines.append(
            f"| {label_of(m)} | {_num(s['pos_mean_err_m'], '.4f')} | {_num(s['pos_rmse_m'], '.4f')} | "
            f"{_num(s['yaw_rmse_rad'], '.4f')} | {_num(s['anees'], '.2f')} | {s['n_fused']:.0f} | {s['n_gated']:.0f} | "
            f"{s['n_skipped']:.0f} |"
        )
    lo, hi = next(iter(methods.values()))["anees_bounds_95"]
    lines += ["", f"95 % band of a consistent filter's per-step ANEES over {n_seeds} independent seed(s): [{lo:.2f}, {hi:.2f}]."]
    return "\n".join(lines) + "\n"


def sweep_table(rows: list[dict]) -> str:
    methods = list(rows[0]["methods"])
    head = "| p | " + " | ".join(f"{label_of(m)} mean err [m]" for m in methods)
    head += " | " + " | ".join(f"{label_of(m)} ANEES" for m in methods) + " |"
    lines = [head, "|" + "---|" * (1 + 2 * len(methods))]
    for row in rows:
        ms = row["methods"]
        lines.append(
            f"| {row['p']:.2f} | "
            + " | ".join(f"{ms[m]['pos_mean_err_m']:.4f}" for m in methods)
            + " | "
            + " | ".join(f"{ms[m]['anees']:.1f}" for m in methods)
            + " |"
        )
    return "\n".join(lines) + "\n"


def mean_over_seeds(results: Sequence[SeedResult], method: str, what: str) -> np.ndarray:
    """Per step: the mean of one error over seeds and robots (RMS for yaw)."""
    stacked = np.array([getattr(r.methods[method].errors, what) for r in results])
    if what == "yaw_err_rad":
        return np.sqrt(np.mean(stacked**2, axis=(0, 2)))
    return np.mean(stacked, axis=(0, 2))

#!/usr/bin/env python3
"""Soak: a real-time team of N agents for a chosen duration, watched.

    python scripts/soak.py --duration-s 600            # the 10-minute figure
    python scripts/soak.py --duration-s 60 --out runs/soak

Runs ``swarmloc swarm --robots N --realtime`` for the duration, and every
``--every-s`` reads each agent's status file (CPU, RSS, queue lengths; the
agents rewrite it every 2 s). At the end it prints, per agent and for the
team, RSS and CPU use in the first and the last third of the run and the
largest queue, and says whether they stayed flat: RSS grew by less than
``--rss-growth-mb``, no queue grew without bound, no agent died, and the run
exited 0. The time series goes to ``<out>/soak.json``, with a plot
``<out>/soak.png`` if matplotlib is installed. Exit code 0 when flat, 1 if not.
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

SWARMLOC = str(Path(sys.executable).with_name("swarmloc"))
STEP_S = 0.05


def read_status(folder: Path) -> dict[str, dict]:
    out = {}
    for p in sorted(folder.glob("*.status.json")):
        try:
            out[p.name.removesuffix(".status.json")] = json.loads(p.read_text())
        except (OSError, ValueError):
            pass  # being replaced: the next sample has it
    return out


def thirds(series: list[tuple[float, float]]) -> tuple[float, float]:
    """Median of the first and of the last third of (t, value) samples."""
    n = max(1, len(series) // 3)
    return statistics.median(v for _, v in series[:n]), statistics.median(v for _, v in series[-n:])


def cpu_rate(series: list[tuple[float, float]]) -> tuple[float, float]:
    """CPU use (cores) over the first and the last third, from (wall_s, cpu_s) samples."""
    n = max(2, len(series) // 3)
    first, last = series[:n], series[-n:]
    rate = lambda s: (s[-1][1] - s[0][1]) / max(1e-9, s[-1][0] - s[0][0])  # noqa: E731
    return rate(first), rate(last)


def plot(path: Path, samples: list[dict]) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    robots = sorted({r for s in samples for r in s["agents"]})
    for r in robots:
        pts = [(s["t_s"], s["agents"][r]) for s in samples if r in s["agents"]]
        axes[0].plot([t for t, _ in pts], [a["rss_mb"] for _, a in pts], lw=0.8)
        axes[1].plot([t for t, _ in pts], [a["cpu_s"] for _, a in pts], lw=0.8)
        axes[2].plot([t for t, _ in pts], [sum(a["queues"].values()) for _, a in pts], lw=0.8)
    for ax, label in zip(axes, ("RSS [MB]", "CPU time [s]", "queued inputs + requests")):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time since start [s]")
    axes[0].set_title(f"soak: {len(robots)} agents in real time")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration-s", type=float, default=60.0, help="how long the team runs (default: 60)")
    ap.add_argument("--robots", type=int, default=20, help="team size (default: 20)")
    ap.add_argument("--every-s", type=float, default=5.0, help="sampling period (default: 5)")
    ap.add_argument("--rss-growth-mb", type=float, default=5.0,
                    help="largest RSS growth of an agent, first third to last, still called flat (default: 5)")
    ap.add_argument("--out", type=Path, help="run folder (default: a temporary one)")
    args = ap.parse_args()
    if args.duration_s < 3 * args.every_s:
        sys.exit("soak: --duration-s must cover at least three samples (3 × --every-s)")
    tmp = None if args.out else tempfile.TemporaryDirectory()
    out = args.out or Path(tmp.name) / "soak"
    steps = int(args.duration_s / STEP_S)
    p = subprocess.Popen([SWARMLOC, "swarm", "--out", str(out), "--force", "--robots", str(args.robots),
                          "--steps", str(steps), "--p", "0.1", "--realtime", "--quiet"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    samples: list[dict] = []
    t0 = time.monotonic()
    try:
        while p.poll() is None:
            time.sleep(args.every_s)
            agents = read_status(out / "agents")
            if agents:
                samples.append({"t_s": round(time.monotonic() - t0, 2), "agents": agents})
                print(f"soak: {samples[-1]['t_s']:6.0f} s, {len(agents)} agents, "
                      f"RSS max {max(a['rss_mb'] for a in agents.values()):.1f} MB, "
                      f"queues max {max(sum(a['queues'].values()) for a in agents.values())}", file=sys.stderr)
        _, stderr = p.communicate()
    finally:
        if p.poll() is None:
            p.terminate()
            p.wait()
    ok = p.returncode == 0
    rows = {}
    for r in sorted({r for s in samples for r in s["agents"]}):
        own = [s["agents"][r] | {"t_s": s["t_s"]} for s in samples if r in s["agents"]]
        rss0, rss1 = thirds([(a["t_s"], a["rss_mb"]) for a in own])
        cpu0, cpu1 = cpu_rate([(a["wall_s"], a["cpu_s"]) for a in own])
        q = [sum(a["queues"].values()) for a in own]
        qn = max(1, len(q) // 3)
        rows[r] = {"rss_first_mb": round(rss0, 1), "rss_last_mb": round(rss1, 1), "cpu_first": round(cpu0, 3),
                   "cpu_last": round(cpu1, 3), "queue_max": max(q), "queue_last_third_max": max(q[-qn:]),
                   "samples": len(own)}
    growth = max((v["rss_last_mb"] - v["rss_first_mb"] for v in rows.values()), default=0.0)
    flat = ok and len(rows) == args.robots and growth < args.rss_growth_mb and all(
        v["queue_last_third_max"] <= max(10, 2 * v["queue_max"]) for v in rows.values())
    team = {"agents": len(rows), "exit_code": p.returncode, "rss_growth_max_mb": round(growth, 2),
            "rss_last_median_mb": statistics.median(v["rss_last_mb"] for v in rows.values()) if rows else None,
            "cpu_first_median": statistics.median(v["cpu_first"] for v in rows.values()) if rows else None,
            "cpu_last_median": statistics.median(v["cpu_last"] for v in rows.values()) if rows else None,
            "queue_max": max((v["queue_max"] for v in rows.values()), default=None), "flat": flat,
            "duration_s": args.duration_s, "robots": args.robots}
    out.mkdir(parents=True, exist_ok=True)
    (out / "soak.json").write_text(json.dumps({"team": team, "agents": rows, "samples": samples}, indent=1) + "\n")
    plot(out / "soak.png", samples)
    print(f"soak: {len(rows)} agents for {args.duration_s:g} s, exit code {p.returncode}; RSS median "
          f"{team['rss_last_median_mb']} MB, largest growth {growth:.2f} MB; CPU per agent (cores, medians) "
          f"{team['cpu_first_median']} first third, {team['cpu_last_median']} last third; largest queue "
          f"{team['queue_max']}: {'flat' if flat else 'NOT FLAT'}")
    if not ok:
        print(stderr.strip()[-2000:], file=sys.stderr)
    print(json.dumps(team))
    if tmp is not None:
        tmp.cleanup()
    return 0 if flat else 1


if __name__ == "__main__":
    raise SystemExit(main())

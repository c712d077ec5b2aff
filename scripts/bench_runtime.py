#!/usr/bin/env python3
"""Benchmark of the distributed runtime, with real processes over loopback.

Each figure comes from the real `swarmloc swarm` command; times are medians
of repeated runs, and the in-process reference is timed in the same run.

1. Lockstep paper run (N = 5, 1000 steps, p = 0.5): the whole command,
   start-up included (target <= 5 s, >= 10x real time), and its ratio to
   the in-process DE-EKF on the same seed.
2. Real time at N = 5: detection-to-corrected-estimate latency (target
   p99 <= 10 ms), end to end: from the simhub publishing a
   robot's sensors (stamped with the wall clock) to its agent publishing
   its estimate, over the steps where a teammate's belief came and was
   tested, or was due and missed the deadline; as the agents measure it;
   medians over --repeat runs (--only latency runs this section alone). Also over every step with a detection of a
   teammate (the anchor's, which never fuse, and detections refused by the
   order too), inside the agents (inputs complete -> estimate), and as an
   observer sees it (one run with --tap: the launcher receives the sensors
   -> it receives the estimate).
3. Scale in real time at 20 Hz: N = 5 and 20 as peers, N = 50 through the
   router: late steps (target for N = 20: < 1 %, median of --repeat runs),
   CPU and peak RSS per agent.
4. Agent RSS over a long lockstep run (target: flat within 5 MB).
5. Real-time mean error against lockstep on the same seeds (target: 10 %).
6. The viewer in real time at N = 20 (--rerun save): its lag from a
   message's arrival to its logging, its largest backlog, and its CPU.

The last line is JSON.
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


def swarm(out: Path, *args: str, timeout: float = 1800) -> tuple[float, dict]:
    t0 = time.perf_counter()
    r = subprocess.run([SWARMLOC, "swarm", "--out", str(out), "--quiet", "--force", *args],
                       capture_output=True, text=True, timeout=timeout)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"bench: swarm {' '.join(args)} failed ({r.returncode}):\n{r.stderr[-2000:]}")
    return wall, json.loads((out / "summary.json").read_text())


def in_process_s(seed: int, p: float, steps: int) -> float:
    from simhub.config import ScenarioConfig
    from simhub.scenario import simulate
    from swarmloc.eval.methods import run_de_ekf

    t0 = time.perf_counter()
    run_de_ekf(simulate(ScenarioConfig(p=p, steps=steps), seed))
    return time.perf_counter() - t0


def agents_stats(summary: dict, wall_s: float) -> dict:
    reps = [a for a in summary["agents"].values() if a]
    cpu = [a["cpu_s"] for a in reps]
    rss = [a["max_rss_mb"] for a in reps]
    return {
        "agent_cpu_pct_mean": round(100 * statistics.mean(cpu) / wall_s, 1),
        "agents_cpu_cores_total": round(sum(cpu) / wall_s, 2),
        "agent_rss_mb_mean": round(statistics.mean(rss), 1),
        "agent_rss_mb_max": round(max(rss), 1),
    }


def viewer_section(tmp: Path, steps: int) -> int:
    wall, s = swarm(tmp / "v20", "--robots", "20", "--steps", str(steps), "--seed", "1", "--p", "0.1053",
                    "--realtime", "--rerun", "save")
    v = s["viewer"]
    res = {"steps": steps, "lag_ms": v["lag_ms"], "max_backlog": v["max_backlog"],
           "viewer_cpu_pct": round(100 * v["cpu_s"] / v["wall_s"], 1), "late_steps": s["transport"]["late_steps"],
           "estimates_logged": v["logged_estimates"], "max_backlog_per_10s": v["max_backlog_per_10s"]}
    print(f"viewer, real time N=20, {steps} steps: lag p50 {v['lag_ms']['p50']} ms, p99 {v['lag_ms']['p99']} ms; "
          f"max backlog {v['max_backlog']} messages; CPU {res['viewer_cpu_pct']} % of a core; "
          f"late steps {res['late_steps']}; largest backlog per 10 s: {v['max_backlog_per_10s']}")
    print(json.dumps({"bench": "runtime-viewer", "results": res}))
    return 0


def latency_section(tmp: Path, repeat: int, steps: int) -> dict:
    """Latency in real time at N = 5, p = 0.5: medians over repeated runs, then one tapped run."""
    rt5 = ("--robots", "5", "--steps", str(steps), "--seed", "1", "--p", "0.5", "--realtime")
    lat_runs = []
    for i in range(repeat):
        _, s = swarm(tmp / "lat", *rt5)
        t = s["transport"]
        lat_runs.append((t["latency_ms"]["p50"], t["latency_ms"]["p99"],
                         t["in_agent_latency_ms"]["p50"], t["in_agent_latency_ms"]["p99"],
                         t["latency_all_detection_steps_ms"]["p50"], t["latency_all_detection_steps_ms"]["p99"]))
    _, tapped = swarm(tmp / "lat-tap", *rt5, "--tap")
    med = lambda i: statistics.median(r[i] for r in lat_runs)  # noqa: E731
    return {
        "runs": repeat, "steps": steps, "p": 0.5,
        "e2e_p50_ms": med(0), "e2e_p99_ms": med(1), "in_agent_p50_ms": med(2), "in_agent_p99_ms": med(3),
        "all_detection_steps_p50_ms": med(4), "all_detection_steps_p99_ms": med(5),
        "per_run_e2e_p50_p99_in_agent_p50_p99_all_steps_p50_p99_ms": lat_runs,
        "observed_by_tap_ms": tapped["transport"]["observed_latency_ms"],
        "note": "e2e: detection -> corrected estimate, over the steps where a teammate's belief came and was "
                "tested or was due and missed the deadline; all_detection_steps: every step with a detection of "
                "a teammate; percentiles from the agents are upper edges of 2.3 % bins",
    }


def latency_rows(lat: dict, repeat: int) -> list[tuple[str, object, str]]:
    return [
        (f"real time N=5, p=0.5: detection -> corrected estimate p50 [ms, median of {repeat}]",
         lat["e2e_p50_ms"], ""),
        (f"real time N=5, p=0.5: detection -> corrected estimate p99 [ms, median of {repeat}]",
         lat["e2e_p99_ms"], "<= 10"),
        ("  every step with a detection of a teammate p50 / p99 [ms]",
         f"{lat['all_detection_steps_p50_ms']} / {lat['all_detection_steps_p99_ms']}", ""),
        ("  inside the agents p50 / p99 [ms]", f"{lat['in_agent_p50_ms']} / {lat['in_agent_p99_ms']}", ""),
        ("  as the launcher's tap sees it p50 / p99 [ms]",
         f"{lat['observed_by_tap_ms']['p50']} / {lat['observed_by_tap_ms']['p99']}", ""),
    ]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3, help="runs per timed figure; the median is reported (default: 3)")
    ap.add_argument("--realtime-steps", type=int, default=400, help="steps of each real-time run (default: 400, 20 s)")
    ap.add_argument("--long-steps", type=int, default=20000, help="steps of the RSS run (default: 20000)")
    ap.add_argument("--seeds", type=int, default=3, help="seeds for real time against lockstep (default: 3)")
    ap.add_argument("--only", choices=("viewer", "latency"), help="run one section only")
    args = ap.parse_args()
    if args.only == "viewer":
        return viewer_section(Path(tempfile.mkdtemp(prefix="bench-viewer-")), args.realtime_steps)
    if args.only == "latency":
        lat = latency_section(Path(tempfile.mkdtemp(prefix="bench-latency-")), args.repeat, args.realtime_steps)
        for name, value, target in latency_rows(lat, args.repeat):
            print(f"{name:<74} {str(value):>14} {target:>12}")
        print(json.dumps({"bench": "runtime", "results": {"latency_n5": lat}}))
        return 0
    tmp = Path(tempfile.mkdtemp(prefix="bench-runtime-"))
    results: dict = {}

    # 1. Lockstep paper run, side by side with the in-process reference.
    walls, refs = [], []
    for i in range(args.repeat):
        wall, s = swarm(tmp / "lock", "--robots", "5", "--steps", "1000", "--seed", "3", "--p", "0.5", "--lockstep")
        walls.append(wall)
        refs.append(in_process_s(3, 0.5, 1000))
    lock_s, ref_s = statistics.median(walls), statistics.median(refs)
    results["lockstep"] = {"wall_s_median": round(lock_s, 3), "wall_s_all": [round(w, 3) for w in walls],
                           "faster_than_real_time": round(50.0 / lock_s, 1),
                           "in_process_s_median": round(ref_s, 3), "ratio_to_in_process": round(lock_s / ref_s, 1)}

    results["latency_n5"] = latency_section(tmp, args.repeat, args.realtime_steps)

    # 3. Scale in real time at 20 Hz.
    scale = {}
    for n, extra in ((5, ()), (20, ()), (50, ("--router",))):
        # The same load per robot at every size: about 2 detections per robot and step.
        p = round(min(1.0, 2.0 / (n - 1)), 4)
        # N = 20 carries a target: repeated, and the run with the median late steps is reported.
        runs = []
        for _ in range(args.repeat if n == 20 else 1):
            wall, s = swarm(tmp / f"rt{n}", "--robots", str(n), "--steps", str(args.realtime_steps), "--seed", "1",
                            "--p", str(p), "--realtime", *extra)
            runs.append((s["transport"]["late_steps"] or 0, wall, s))
        late, wall, s = sorted(runs, key=lambda r: r[0])[len(runs) // 2]
        t = s["transport"]
        scale[n] = {"topology": "router" if extra else "peer", "p": s["p"], "late_steps": late,
                    "late_steps_all_runs": [r[0] for r in runs],
                    "late_pct": round(100 * late / args.realtime_steps, 2),
                    "latency_ms": t["latency_ms"], "in_agent_latency_ms": t["in_agent_latency_ms"],
                    "reply_timeouts": sum(a["skipped_timeout"] for a in s["agents"].values() if a),
                    "detections": t["detections"],
                    **agents_stats(s, s["wall_time_s"] or wall)}
    results["realtime_scale"] = scale

    # 4. RSS over a long run.
    _, s = swarm(tmp / "long", "--robots", "5", "--steps", str(args.long_steps), "--seed", "5", "--p", "0.5", "--lockstep")
    growth = []
    for a in s["agents"].values():
        samples = [mb for step, mb in a["rss_samples"] if step >= 1000]
        growth.append(max(samples) - min(samples) if len(samples) >= 2 else 0.0)
    results["rss_long_run"] = {"steps": args.long_steps, "max_growth_mb_after_step_1000": round(max(growth), 2)}

    # 5. Real time against lockstep, same seeds.
    pairs = []
    for seed in range(args.seeds):
        common = ("--robots", "5", "--steps", "1000", "--seed", str(seed), "--p", "0.5")
        _, lock = swarm(tmp / "l", *common, "--lockstep")
        _, real = swarm(tmp / "r", *common, "--realtime")
        pairs.append((lock["methods"]["de-ekf"]["pos_mean_err_m"], real["methods"]["de-ekf"]["pos_mean_err_m"]))
    lock_mean = statistics.mean(a for a, _ in pairs)
    real_mean = statistics.mean(b for _, b in pairs)
    results["realtime_vs_lockstep"] = {"seeds": args.seeds, "lockstep_mean_err_m": round(lock_mean, 5),
                                       "realtime_mean_err_m": round(real_mean, 5),
                                       "relative_difference_pct": round(100 * (real_mean - lock_mean) / lock_mean, 2),
                                       "per_seed": pairs}

    r = results
    lat = r["latency_n5"]
    print(f"machine: {os.cpu_count()} cores, python {sys.version.split()[0]}")
    print(f"{'figure':<74} {'value':>14} {'target':>12}")
    rows = [
        ("lockstep N=5, 1000 steps, whole command [s, median]", r["lockstep"]["wall_s_median"], "<= 5"),
        ("  faster than real time [x]", r["lockstep"]["faster_than_real_time"], ">= 10"),
        ("  ratio to the in-process DE-EKF [x]", r["lockstep"]["ratio_to_in_process"], ""),
        *latency_rows(lat, args.repeat),
    ]
    for n in (5, 20, 50):
        x = scale[n]
        rows += [
            (f"real time N={n} ({x['topology']}, p={x['p']}): late steps [%"
             + (f", median of {len(x['late_steps_all_runs'])} runs: {x['late_steps_all_runs']} steps]" if n == 20 else "]"),
             x["late_pct"], "< 1" if n == 20 else ""),
            (f"  latency end to end p50 / p99 [ms]", f"{x['latency_ms']['p50']} / {x['latency_ms']['p99']}", ""),
            (f"  in-agent latency p50 / p99 [ms]", f"{x['in_agent_latency_ms']['p50']} / {x['in_agent_latency_ms']['p99']}", ""),
            (f"  replies skipped at the deadline / detections", f"{x['reply_timeouts']} / {x['detections']}", ""),
            (f"  agent CPU [% of a core, mean]", x["agent_cpu_pct_mean"], ""),
            (f"  agent peak RSS [MB, mean / max]", f"{x['agent_rss_mb_mean']} / {x['agent_rss_mb_max']}", ""),
        ]
    rows += [
        (f"agent RSS growth over {args.long_steps} steps [MB]", r["rss_long_run"]["max_growth_mb_after_step_1000"], "<= 5"),
        (f"real time vs lockstep mean error, {args.seeds} seeds [%]", r["realtime_vs_lockstep"]["relative_difference_pct"], "within 10"),
    ]
    for name, value, target in rows:
        print(f"{name:<74} {str(value):>14} {target:>12}")
    print(json.dumps({"bench": "runtime", "results": results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

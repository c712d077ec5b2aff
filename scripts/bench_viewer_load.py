#!/usr/bin/env python3
"""How long a finished run's recording takes to show in the Rerun web viewer,
in a headless Chromium: as the viewer wrote it and served as a stream (by
the Rerun server), against compacted (``rerun rrd optimize``, as every run
now ends) and served as a file (as ``swarmloc view`` does).

    python scripts/bench_viewer_load.py --robots 5 --steps 600 --repeat 3

One run makes the recording (``swarm --rerun save --rerun-keep-chunks``);
a copy is compacted. Each way is timed ``--repeat`` times, alternating,
from opening the page until its world view draws the team and stops
changing (the last step is in). Prints the chunks and bytes of each file,
the median seconds of each way, their ratio, and a JSON line.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from protocol.session import free_ports
from swarmloc.viz.browser import chromium, time_until_shown
from swarmloc.viz.web import (optimize_recording, rerun_env, rerun_executable, serve, start_web_viewer, stop,
                               viewer_url)

SWARMLOC = str(Path(sys.executable).with_name("swarmloc"))


def chunks(rrd: Path) -> int:
    done = subprocess.run([rerun_executable(), "rrd", "stats", str(rrd)], capture_output=True, text=True, env=rerun_env())
    out, err = done.stdout, done.stderr
    found = re.findall(r"^num_chunks = (\d[\d ]*)", out + err, flags=re.M)
    return max((int(n.replace(" ", "")) for n in found), default=-1)


def as_stream(browser, rrd: Path, shot: Path, robots: int, timeout_s: float) -> float:
    """The Rerun server holds the file and streams it to the page."""
    web, grpc = free_ports(2)
    proc = start_web_viewer(["--web-viewer-port", str(web), "--port", str(grpc), str(rrd)], [web, grpc])
    try:
        url = viewer_url(web, f"rerun+http://127.0.0.1:{grpc}/proxy")
        return time_until_shown(browser, url, shot, robots, timeout_s).seconds
    finally:
        stop(proc)


def as_file(browser, run_dir: Path, shot: Path, robots: int, timeout_s: float) -> float:
    served = serve(run_dir)
    try:
        return time_until_shown(browser, served.url, shot, robots, timeout_s).seconds
    finally:
        served.stop()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", type=int, default=5)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--timeout-s", type=float, default=400.0, help="give up on a page after this long")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp)
        run = base / "run"
        r = subprocess.run([SWARMLOC, "swarm", "--out", str(run), "--robots", str(args.robots), "--steps",
                            str(args.steps), "--seed", "3", "--rerun", "save", "--rerun-keep-chunks", "--quiet"],
                           capture_output=True, text=True)
        if r.returncode != 0:
            print(r.stderr, file=sys.stderr)
            return 1
        raw = base / "raw" / "recording.rrd"
        raw.parent.mkdir()
        shutil.copy(run / "recording.rrd", raw)
        optimize_recording(run / "recording.rrd")
        files = {"as written": raw, "compacted": run / "recording.rrd"}
        for name, f in files.items():
            print(f"{name}: {chunks(f)} chunks, {f.stat().st_size / 1e6:.1f} MB")
        times: dict[str, list[float]] = {"as written, streamed": [], "compacted, as a file": []}
        with chromium() as browser:
            for _ in range(args.repeat):
                streamed = as_stream(browser, raw, base / "a.png", args.robots, args.timeout_s)
                times["as written, streamed"].append(streamed)
                times["compacted, as a file"].append(as_file(browser, run, base / "b.png", args.robots, args.timeout_s))
                print(", ".join(f"{k} {v[-1]:.1f} s" for k, v in times.items()), flush=True)
        medians = {k: statistics.median(v) for k, v in times.items()}
        for k, v in medians.items():
            print(f"{k}: median {v:.1f} s until the last step is shown")
        ratio = medians["as written, streamed"] / medians["compacted, as a file"]
        print(f"ratio {ratio:.1f}")
        print(json.dumps({"robots": args.robots, "steps": args.steps, "median_s": medians, "ratio": ratio,
                          "chunks": {k: chunks(f) for k, f in files.items()},
                          "bytes": {k: f.stat().st_size for k, f in files.items()}}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

#!/usr/bin/env python3
"""How long a running swarm takes to stop: SIGTERM or SIGINT to the launcher
of ``swarmloc swarm --robots 5 --realtime --rerun save`` (a viewer writing its
recording), until the launcher has exited and every process it started is
gone.

    python scripts/bench_shutdown.py --repeat 5

Prints the median and the largest time per signal, in seconds, and whether
any run recorded a failure. The last line is JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SWARMLOC = str(Path(sys.executable).with_name("swarmloc"))


def running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def one(out: Path, sig: int) -> tuple[float, bool]:
    p = subprocess.Popen([SWARMLOC, "swarm", "--out", str(out), "--robots", "5", "--steps", "100000",
                          "--realtime", "--rerun", "save", "--quiet"], stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                if json.loads((out / "status.json").read_text())["step"] > 100:
                    break
            except (OSError, ValueError, KeyError):
                pass
            time.sleep(0.05)
        pids = list(json.loads((out / "run.json").read_text())["processes"].values())
        t0 = time.perf_counter()
        p.send_signal(sig)
        p.wait(timeout=60)
        while any(running(pid) for pid in pids):
            time.sleep(0.005)
        took_s = time.perf_counter() - t0
        failed = bool(json.loads((out / "summary.json").read_text())["failures"])
        return took_s, failed
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    figures = {}
    with tempfile.TemporaryDirectory() as tmp:
        for sig in (signal.SIGTERM, signal.SIGINT):
            runs = [one(Path(tmp) / f"{sig.name}-{i}", sig) for i in range(args.repeat)]
            times = [t for t, _ in runs]
            figures[sig.name] = {"median_s": round(statistics.median(times), 3), "max_s": round(max(times), 3),
                                 "runs_with_a_failure": sum(f for _, f in runs)}
            print(f"{sig.name}: median {statistics.median(times):.2f} s, max {max(times):.2f} s over "
                  f"{args.repeat} runs; {sum(f for _, f in runs)} recorded a failure")
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Records when each robot's estimates arrive.

``python tests/estimate_times.py CONFIG.json5 OUT.json SECONDS [ROBOTS LAST_STEP]``

A member of the team (it holds a certificate) for the test that splits the
team across network namespaces: run inside the router's namespace, it
writes {robot: [[step, arrival wall time], ...]} when the time is up, or,
given the robots (comma-separated) and the run's last step, once each of
them has sent that step and a second more has passed for any stragglers.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

from protocol.keys import Keys, Leaf
from protocol.messages import Estimate, decode
from protocol.session import ZenohOptions, open_session

_STRAGGLERS_S = 1.0


def main() -> int:
    config, out, seconds = Path(sys.argv[1]), Path(sys.argv[2]), float(sys.argv[3])
    robots = set(sys.argv[4].split(",")) if len(sys.argv) > 4 else set()
    last_step = int(sys.argv[5]) if len(sys.argv) > 5 else -1
    keys = Keys("team")
    times: dict[str, list[tuple[int, float]]] = {}
    lock = threading.Lock()
    ended: set[str] = set()
    all_ended = threading.Event()

    def on_sample(sample) -> None:
        msg = decode(sample.payload.to_bytes())
        if isinstance(msg, Estimate):
            with lock:
                times.setdefault(msg.sender, []).append((msg.step, time.time()))
                if msg.step == last_step and msg.sender in robots:
                    ended.add(msg.sender)
                    if ended == robots:
                        all_ended.set()

    with open_session(ZenohOptions(mode=None, config_file=config)) as s:
        s.declare_subscriber(keys.all_robots(Leaf.ESTIMATE), on_sample)
        # As the launcher does: declared after the subscriber, and the simhub waits for it.
        token = s.liveliness().declare_token(keys.alive_observer("launcher"))
        print("listening", flush=True)
        if not robots:
            time.sleep(seconds)
        elif all_ended.wait(seconds):
            time.sleep(_STRAGGLERS_S)
        token.undeclare()
    with lock:
        out.write_text(json.dumps(times))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

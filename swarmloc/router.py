"""``swarmloc router``: a Zenoh router as a Python session in router mode.

For many agents or several hosts: agents, simhub and viewer run as clients
of it, and it forwards between them.
"""

from __future__ import annotations

import signal
import sys
import threading
from typing import TextIO

from swarmloc.net import ZenohOptions, open_session


def run_router(opts: ZenohOptions, stop: threading.Event | None = None, log: TextIO = sys.stderr) -> None:
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        signal.signal(signal.SIGINT, lambda *_: stop.set())
    with open_session(opts):
        print(f"router: listening on {', '.join(opts.listen)}", file=log, flush=True)
        while not stop.wait(0.5):
            pass
    print("router: stopped", file=log, flush=True)

"""``swarmloc router``: a Zenoh router as a Python session in router mode.

For many agents or several hosts: agents, simhub and viewer run as clients
of it, and it forwards between them.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from typing import TextIO

from protocol.session import SMALL_RUNTIME, ZenohOptions, open_session


def run_router(opts: ZenohOptions, stop: threading.Event | None = None, log: TextIO = sys.stderr,
               exit_with_parent: bool = False) -> None:
    stop = stop or threading.Event()
    parent = os.getppid()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        signal.signal(signal.SIGINT, lambda *_: stop.set())
    with open_session(opts, runtime=SMALL_RUNTIME):
        print(f"router: listening on {', '.join(opts.listen) or 'the endpoints of its config file'}", file=log, flush=True)
        while not stop.wait(0.5):
            if exit_with_parent and os.getppid() != parent:
                print("router: the launcher is gone", file=log, flush=True)
                break
    print("router: stopped", file=log, flush=True)

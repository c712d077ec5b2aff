"""A child process that cannot outlive the process that started it.

Every process swarmloc starts (agents, simhub, router, viewer, the Rerun web
server) runs ``die_with_parent`` between fork and exec: Linux then sends it
SIGTERM the moment its parent dies, even by SIGKILL (``PR_SET_PDEATHSIG``,
kept across exec). Elsewhere it does nothing, and the children's own
``--exit-with-parent`` poll of their parent id is what remains.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
from collections.abc import Callable

_PR_SET_PDEATHSIG = 1


def die_with_parent(sig: int = signal.SIGTERM) -> Callable[[], None]:
    """A ``preexec_fn`` for ``subprocess.Popen``: the child gets ``sig`` when we die."""
    parent = os.getpid()

    def preexec() -> None:
        if sys.platform.startswith("linux"):
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
        if os.getppid() != parent:  # the parent died before the line above: go now
            os._exit(1)

    return preexec

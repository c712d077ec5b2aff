"""Network namespaces for tests that need hosts of their own (``ip netns``).

Needs root and iproute2 (``scripts/test`` installs it); a test that needs
them is skipped, saying why, only where namespaces cannot be made.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


def namespaces_possible() -> str | None:
    """Why namespaces cannot be made here, or None."""
    if shutil.which("ip") is None:
        return "iproute2 is not installed (scripts/test installs it when run as root)"
    if os.geteuid() != 0:
        return "network namespaces need root"
    probe = f"swl-probe-{os.getpid()}"
    r = ip("netns", "add", probe, check=False)
    if r.returncode != 0:
        return f"ip netns add failed: {r.stderr.strip()}"
    ip("netns", "del", probe, check=False)
    return None


def run_in(ns: str, argv: list[str], log: Path, env: dict[str, str] | None = None) -> subprocess.Popen:
    """``argv`` inside namespace ``ns``, in a process group of its own, its output in ``log``."""
    with log.open("w") as f:
        return subprocess.Popen(["ip", "netns", "exec", ns, *argv], stdout=f, stderr=subprocess.STDOUT,
                                start_new_session=True, env=env or {**os.environ, "PYTHONPATH": str(ROOT)})

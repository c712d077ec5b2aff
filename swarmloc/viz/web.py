"""``swarmloc view RUN_DIR``: serve a finished run's recording to a browser.

It runs the Rerun CLI (`rerun --serve-web`) as a child in its own process
group, bound to 127.0.0.1 only, prints the URL, and stops the group on
Ctrl-C or SIGTERM. (The `rerun` script is a wrapper: signalling only its
PID would leave the viewer running.)
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import TextIO

from protocol.session import free_ports, wait_for_port


# Where a native Rerun viewer (`rerun`) listens for a live stream by default.
DEFAULT_RERUN_URL = "rerun+http://127.0.0.1:9876/proxy"


class ViewError(RuntimeError):
    """No recording to show, or the viewer could not start."""


def recording_of(run_dir: Path) -> Path:
    path = run_dir / "recording.rrd" if run_dir.is_dir() else run_dir
    if not path.is_file():
        raise ViewError(f"no recording at {path} (run `swarmloc swarm --rerun save` first)")
    return path


def rerun_executable() -> str:
    """The Rerun viewer's own binary, as shipped in rerun-sdk, if it is there (one
    process, which dies with us); else the ``rerun`` command, a wrapper around it."""
    import importlib.util

    spec = importlib.util.find_spec("rerun_cli")  # finds, without importing rerun
    if spec is not None and spec.origin is not None:
        binary = Path(spec.origin).with_name("rerun")
        if binary.is_file() and os.access(binary, os.X_OK):
            return str(binary)
    exe = Path(sys.executable).with_name("rerun")
    if exe.exists():
        return str(exe)
    found = shutil.which("rerun")
    if not found:
        raise ViewError("the rerun command is not installed (pip install rerun-sdk)")
    return found


def _start_server(rrd: Path | None, web_port: int = 0,
                  ready_timeout_s: float = 30.0) -> tuple[subprocess.Popen, str, str]:
    """`rerun --serve-web` on 127.0.0.1, with the recording ``rrd`` or none (live).

    Returns the process, the URL to open in a browser, and the gRPC URL a
    viewer process streams to.
    """
    grpc_port = free_ports(1)[0] if web_port else 0
    if not web_port:
        web_port, grpc_port = free_ports(2)
    env = {**os.environ, "RERUN_TELEMETRY_ENABLED": "false"}
    proc = subprocess.Popen(
        [rerun_executable(), "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web_port),
         "--port", str(grpc_port), *([str(rrd)] if rrd is not None else [])],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL,
        start_new_session=True, env=env,
    )
    for port in (web_port, grpc_port):
        if not wait_for_port(f"tcp/127.0.0.1:{port}", ready_timeout_s):
            stop(proc)
            raise ViewError(f"the web viewer did not start on 127.0.0.1:{port}")
    grpc_url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
    return proc, f"http://127.0.0.1:{web_port}/?url={grpc_url.replace('+', '%2B')}", grpc_url


def serve(run_dir: Path, web_port: int = 0) -> tuple[subprocess.Popen, str]:
    """Serve a finished run's recording; return the process and the URL to open."""
    proc, url, _ = _start_server(recording_of(run_dir), web_port)
    return proc, url


def serve_live() -> tuple[subprocess.Popen, str, str]:
    """A web viewer with a gRPC proxy for a live stream: process, browser URL, stream URL."""
    return _start_server(None)


def stop(proc: subprocess.Popen) -> None:
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=5)
            return
        except subprocess.TimeoutExpired:
            continue


def run_view(run_dir: Path, web_port: int = 0, log: TextIO = sys.stderr) -> int:
    proc, url = serve(run_dir, web_port)
    print(f"view: serving {recording_of(run_dir)} on 127.0.0.1 only; open {url}  (Ctrl-C to stop)", file=log, flush=True)
    stopping: list[int] = []
    handler = lambda signum, _f: stopping.append(signum)  # noqa: E731
    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    try:
        while not stopping and proc.poll() is None:
            time.sleep(0.2)
    finally:
        stop(proc)
    return 0 if stopping or proc.returncode == 0 else 1

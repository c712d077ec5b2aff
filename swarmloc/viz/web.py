"""``swarmloc view RUN_DIR``: serve a finished run's recording to a browser.

The recording is served as a file, over HTTP from this process, so the
browser downloads it whole and loads it at once (served by the Rerun
server instead, it would come as a live stream, message by message). The
Rerun CLI (`rerun --serve-web URL`) hosts the web viewer that opens it, as
a child in its own process group. Both bind 127.0.0.1 only; Ctrl-C or
SIGTERM stops them. (The `rerun` script is a wrapper: signalling only its
PID would leave the viewer running.)

``optimize_recording`` compacts a finished recording's chunks, as the
viewer does when a run ends: a file of thousands of small chunks loads
slowly.
"""

from __future__ import annotations

import functools
import http.server
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from protocol.session import free_ports, wait_for_port


# Where a native Rerun viewer (`rerun`) listens for a live stream by default.
DEFAULT_RERUN_URL = "rerun+http://127.0.0.1:9876/proxy"


class ViewError(RuntimeError):
    """No recording to show, or the viewer could not start."""


# The first bytes of every Rerun recording file (an .rrd): "RRF", then the format's version.
RRD_MAGIC = b"RRF"


def recording_of(run_dir: Path) -> Path:
    """The recording of a run folder, or the file given, if it is one."""
    path = run_dir / "recording.rrd" if run_dir.is_dir() else run_dir
    if not path.is_file():
        raise ViewError(f"no recording at {path} (run `swarmloc swarm --rerun save` first)")
    with path.open("rb") as f:
        if f.read(len(RRD_MAGIC)) != RRD_MAGIC:
            raise ViewError(f"{path} is not a Rerun recording (an .rrd file starts with {RRD_MAGIC.decode()})")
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


def rerun_env() -> dict[str, str]:
    """The environment of a Rerun CLI child: its usage analytics off, whatever the user's own Rerun config says.

    The CLI reads whether to send them from ``$XDG_CONFIG_HOME/rerun/analytics.json``, which it creates, with
    analytics on, the first time it runs (only ``CI`` in the environment stops that). Our children read a config
    of their own, which ``rerun analytics disable`` wrote, so a user's own choice and file stay as they are: in
    the user's cache folder, or in the temporary folder if that cannot be written."""
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    for base in (cache / "swarmloc" / "rerun-config", Path(tempfile.gettempdir()) / f"swarmloc-rerun-{os.getuid()}"):
        env = {**os.environ, "XDG_CONFIG_HOME": str(base), "RERUN_TELEMETRY_ENABLED": "false"}
        if (base / "rerun" / "analytics.json").is_file():
            return env
        try:
            base.mkdir(parents=True, exist_ok=True)
            subprocess.run([rerun_executable(), "analytics", "disable"], env=env, capture_output=True, timeout=30)
        except (OSError, subprocess.SubprocessError):
            continue
        if (base / "rerun" / "analytics.json").is_file():
            return env
    raise ViewError(f"cannot switch Rerun's usage analytics off (no config could be written in {cache} or the "
                    "temporary folder), so no Rerun process is started")


def start_web_viewer(args: list[str], ports: list[int], ready_timeout_s: float = 30.0,
                     bind: str = "127.0.0.1") -> subprocess.Popen:
    """``rerun --serve-web ARGS`` on ``bind`` (loopback unless told), in its own
    process group, once it listens on ``ports``. ViewError if a port is taken, or Rerun does not start: with
    the last line Rerun said."""
    for port in ports:  # else the port answers at once, from the process that holds it, and Rerun fails
        if not _free(bind, port):
            raise ViewError(f"port {port} on {bind} is in use by another process: pick another")
    proc = subprocess.Popen(
        [rerun_executable(), "--serve-web", "--bind", bind, *args],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
        start_new_session=True, env=rerun_env(),
    )
    said = _LastLine(proc.stderr)
    deadline = time.monotonic() + ready_timeout_s
    for port in ports:
        while not wait_for_port(f"tcp/127.0.0.1:{port}", 0.2):
            if proc.poll() is not None or time.monotonic() > deadline:
                stop(proc)
                raise ViewError(f"the web viewer did not start on 127.0.0.1:{port} ({said.line or 'it said nothing'})")
    return proc


class _LastLine:
    """The last line a child writes to ``stream``, read on a thread of its own until the child closes it: what
    a child that fails said, kept without a file or a pipe that fills."""

    def __init__(self, stream: Any) -> None:
        self.line = ""
        threading.Thread(target=self._read, args=(stream,), daemon=True).start()

    def _read(self, stream: Any) -> None:
        for raw in stream:
            text = raw.decode(errors="replace").strip()
            if text:
                self.line = text
        stream.close()


def _free(host: str, port: int) -> bool:
    """Whether ``port`` on ``host`` can be listened on now."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as a server binds: TIME_WAIT is no holder
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def viewer_url(web_port: int, data_url: str) -> str:
    """The page of the web viewer on ``web_port`` that opens ``data_url``."""
    return f"http://127.0.0.1:{web_port}/?url={urllib.parse.quote(data_url, safe='')}"


def serve_live(ports: tuple[int, int] | None = None, allow_remote: bool = False) -> tuple[subprocess.Popen, str, str]:
    """A web viewer with a gRPC proxy for a live stream: process, browser URL, stream URL.
    ``ports``: (web, gRPC), else free ones; ``allow_remote``: on every interface (in a
    container whose ports are published), not loopback only."""
    web_port, grpc_port = ports or free_ports(2)
    proc = start_web_viewer(["--web-viewer-port", str(web_port), "--port", str(grpc_port)], [web_port, grpc_port],
                            bind="0.0.0.0" if allow_remote else "127.0.0.1")
    grpc_url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
    return proc, viewer_url(web_port, grpc_url), grpc_url


class _FileHandler(http.server.SimpleHTTPRequestHandler):
    """One file of a folder, readable by the web viewer's page (another port: another
    origin); every other path is 404, for the run folder holds private keys too."""

    served_name = ""

    def send_head(self) -> Any:
        if self.path.split("?", 1)[0] != "/" + self.served_name:
            self.send_error(404)
            return None
        return super().send_head()

    def end_headers(self) -> None:
        self.send_header("Access-Control-Allow-Origin", "*")
        super().end_headers()

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base class's name
        pass


@dataclass
class Served:
    """A finished recording on show: the URL to open, and what serves it."""

    url: str
    viewer: subprocess.Popen  # the Rerun web viewer's process group
    files: http.server.ThreadingHTTPServer  # the recording, as a file

    def stop(self) -> None:
        stop(self.viewer)
        self.files.shutdown()
        self.files.server_close()


def serve(run_dir: Path, web_port: int = 0) -> Served:
    """Serve a finished run's recording as a file, with a web viewer that opens it."""
    rrd = recording_of(run_dir).resolve()
    handler = functools.partial(type("_RecordingHandler", (_FileHandler,), {"served_name": rrd.name}),
                                directory=str(rrd.parent))
    files = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=files.serve_forever, name="recording-file", daemon=True).start()
    file_url = f"http://127.0.0.1:{files.server_address[1]}/{rrd.name}"
    web_port = web_port or free_ports(1)[0]
    try:
        proc = start_web_viewer(["--web-viewer-port", str(web_port), file_url], [web_port])
    except BaseException:
        files.shutdown()
        files.server_close()
        raise
    return Served(viewer_url(web_port, file_url), proc, files)


OPTIMIZE_TIMEOUT_S = 300.0


def optimize_recording(rrd: Path, timeout_s: float = OPTIMIZE_TIMEOUT_S) -> tuple[int, int]:
    """Compact ``rrd``'s chunks in place (``rerun rrd optimize``); return its size
    in bytes before and after. ViewError if Rerun fails; the file is then kept as it was."""
    tmp = rrd.with_name(rrd.name + ".optimizing")
    before = rrd.stat().st_size
    try:
        done = subprocess.run([rerun_executable(), "rrd", "optimize", str(rrd), "-o", str(tmp)],
                              capture_output=True, text=True, timeout=timeout_s, env=rerun_env(),
                              stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        tmp.unlink(missing_ok=True)
        raise ViewError(f"rerun rrd optimize took over {timeout_s:g} s; {rrd} kept as it was") from None
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise ViewError(f"rerun rrd optimize could not run ({exc}); {rrd} kept as it was") from None
    if done.returncode != 0 or not tmp.is_file():
        tmp.unlink(missing_ok=True)
        last = (done.stderr.strip().splitlines() or ["no output"])[-1]
        raise ViewError(f"rerun rrd optimize failed ({last}); {rrd} kept as it was")
    os.replace(tmp, rrd)
    return before, rrd.stat().st_size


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
    served = serve(run_dir, web_port)
    proc = served.viewer
    print(f"view: serving {recording_of(run_dir)} on 127.0.0.1 only; open {served.url}  (Ctrl-C to stop)",
          file=log, flush=True)
    stopping: list[int] = []
    handler = lambda signum, _f: stopping.append(signum)  # noqa: E731
    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    try:
        while not stopping and proc.poll() is None:
            time.sleep(0.2)
    finally:
        served.stop()
    return 0 if stopping or proc.returncode == 0 else 1

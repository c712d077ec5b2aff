"""docker-compose.yml, made real without a Docker engine.

Statically: the file (and its 8-robot override) validates against the
compose specification; every command parses with our own CLI; the router's
JSON5 config is the one the certs service writes; the images are pinned,
multi-stage and non-root, and only the viewer's carries rerun-sdk.

For real: every service's command runs as a process, with its service's
environment, in a network namespace of its own whose /etc/hosts names the
router (compose's DNS does that), the `runs` volume at a temporary folder,
and swarmloc's router standing in for zenohd with the repository's config.
The demo must end by itself and write its summary and recording.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import tomllib
from importlib.metadata import version
from pathlib import Path

import numpy as np
import pytest
import yaml

from protocol.ids import team_ids
from simhub.config import ScenarioConfig
from simhub.scenario import simulate
from swarmloc.eval.methods import run_de_ekf
from swarmloc.cli import build_parser, main
from tests.conftest import SWARMLOC
from tests.netns import ip, namespaces_possible, run_in
from tests.test_swarm import read_states

ROOT = Path(__file__).resolve().parent.parent
VOLUME = "/runs"  # where the services mount the `runs` volume
ZENOHD_CONFIG = "/etc/zenoh/zenohd.json5"  # where the router service mounts docker/zenohd.json5


def _compose(name: str = "docker-compose.yml") -> dict:
    return yaml.safe_load((ROOT / name).read_text())


def _dockerfile_stages() -> dict[str, str]:
    """Each stage of the Dockerfile: its name, and its text."""
    text = (ROOT / "Dockerfile").read_text()
    parts = re.split(r"^FROM ", text, flags=re.M)[1:]
    return {re.match(r"\S+ AS (\S+)", p).group(1): p for p in parts}


@pytest.mark.parametrize("files", [["docker-compose.yml"], ["docker-compose.yml", "docker-compose.n8.yml"]])
def test_the_compose_files_validate_against_the_compose_specification(files, tmp_path):
    for name in files:
        r = subprocess.run([str(Path(sys.executable).with_name("check-jsonschema")), "--builtin-schema",
                            "vendor.compose-spec", str(ROOT / name)], capture_output=True, text=True)
        assert r.returncode == 0, r.stdout + r.stderr


def test_services_and_commands_parse_with_our_own_cli(tmp_path):
    """Every service takes its Zenoh settings from the file the certs service writes;
    those files, written here by the same command, put everyone behind the router."""
    services = _compose()["services"]
    agents = {name: s for name, s in services.items() if name.startswith("agent-")}
    assert set(services) == {"certs", "router", "collector", "viewer", "simhub", *agents}
    parser = build_parser()
    certs = parser.parse_args(services["certs"]["command"])
    assert certs.command == "certs" and certs.router == "tls/router:7447" and certs.allow_remote
    folder = Path(certs.out)
    hub = parser.parse_args(services["simhub"]["command"])
    assert hub.command == "simhub" and hub.zenoh_config == folder / "simhub.json5"
    assert set(hub.observers.split(",")) == {"launcher", "viewer"}  # nothing is published before they listen
    team = team_ids(hub.cfg_robots or 5)
    assert certs.robot_ids.split(",") == list(team)
    ids = []
    for name, svc in agents.items():
        args = parser.parse_args(svc["command"])
        assert args.command == "agent" and name == f"agent-{args.id}"
        assert args.seed == hub.seed
        assert args.zenoh_config == folder / f"{args.id}.json5" and not args.connect and args.mode is None
        assert svc["depends_on"]["certs"] == {"condition": "service_completed_successfully"}
        health = parser.parse_args(svc["healthcheck"]["test"][2:])  # [CMD, swarmloc, ...]
        assert health.command == "health" and health.id == args.id and health.zenoh_config == args.zenoh_config
        ids.append(args.id)
    assert sorted(ids) == sorted(team)
    collect = parser.parse_args(services["collector"]["command"])
    assert collect.command == "collect" and collect.seed == hub.seed and collect.cfg_p == hub.cfg_p
    assert collect.zenoh_config == folder / "launcher.json5"
    viewer = parser.parse_args(services["viewer"]["command"])
    assert viewer.command == "viewer" and viewer.zenoh_config == folder / "viewer.json5" and viewer.serve
    assert viewer.save.parent == collect.out and viewer.report.parent == collect.out
    for svc in agents.values():
        assert Path(parser.parse_args(svc["command"]).report).parent.parent == collect.out

    # What the certs service writes, written here by the same command line into tmp_path.
    argv = services["certs"]["command"]
    argv = [*argv[:argv.index("--out") + 1], str(tmp_path), *argv[argv.index("--out") + 2:]]
    assert main(argv) == 0
    conf = {p.stem: json.loads(p.read_text()) for p in tmp_path.glob("*.json5")}
    assert conf["router"]["mode"] == "router" and conf["router"]["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    for name in ("simhub", "launcher", "viewer", *team):
        assert conf[name]["mode"] == "client" and conf[name]["connect"]["endpoints"] == ["tls/router:7447"]
        tls = conf[name]["transport"]["link"]["tls"]
        assert tls["enable_mtls"] and Path(tls["connect_certificate"]).name == f"{name}.pem"


def test_the_routers_json5_config_is_the_one_the_certs_service_writes(tmp_path):
    import zenoh

    services = _compose()["services"]
    router = services["router"]
    assert router["image"].startswith("eclipse/zenoh:")
    assert f"./docker/zenohd.json5:{ZENOHD_CONFIG}:ro" in router["volumes"]
    assert router["command"][router["command"].index("--config") + 1] == ZENOHD_CONFIG
    text = (ROOT / "docker" / "zenohd.json5").read_text()
    config = zenoh.Config.from_json5(text)  # JSON5, as zenohd reads it
    assert json.loads(config.get_json("listen/endpoints")) == ["tls/0.0.0.0:7447"]
    # The port the clients connect to, and the files the certs service writes, under the volume.
    argv = services["certs"]["command"]
    out = argv[argv.index("--out") + 1]
    assert main([*argv[:argv.index("--out") + 1], str(tmp_path), *argv[argv.index("--out") + 2:]]) == 0
    written = json.loads((tmp_path / "router.json5").read_text().replace(str(tmp_path), out))
    kept = json.loads("\n".join(line for line in text.splitlines() if not line.startswith("//")))
    assert kept == written


def test_router_is_pinned_private_and_quiet():
    router = _compose()["services"]["router"]
    image, tag = router["image"].rsplit(":", 1)
    assert image == "eclipse/zenoh" and tag != "latest"
    # The same minor version as the zenoh our processes speak.
    assert tag.split(".")[:2] == version("eclipse-zenoh").split(".")[:2]
    assert "--no-multicast-scouting" in router["command"]
    assert router["depends_on"]["certs"] == {"condition": "service_completed_successfully"}
    for mapping in router["ports"] + _compose()["services"]["viewer"]["ports"]:
        assert mapping.startswith("127.0.0.1:"), mapping


def test_the_images_are_slim_pinned_and_non_root_and_only_the_viewers_has_rerun():
    stages = _dockerfile_stages()
    assert {"build", "base", "runtime", "viewer"} <= set(stages)
    assert list(stages)[-1] == "runtime"  # the default target
    for name in ("build", "base"):
        assert stages[name].startswith("python:3.11-slim ")
    assert "USER swarm" in stages["base"] and "PIP_CONSTRAINT=/src/docker/constraints.txt" in stages["build"]
    assert re.search(r"/venv/bin/pip install \.\s", stages["build"])  # the runtime's: no extra
    assert '/venv-viewer/bin/pip install ".[viewer]"' in stages["build"]
    assert "COPY --from=build /venv /venv" in stages["runtime"]
    assert "COPY --from=build /venv-viewer /venv" in stages["viewer"]
    for src in re.findall(r"^COPY (?!--from)(\S+)", (ROOT / "Dockerfile").read_text(), flags=re.M):
        assert (ROOT / src).exists(), src
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    names = lambda reqs: {re.split(r"[<>=\[ ]", r, maxsplit=1)[0].lower() for r in reqs}  # noqa: E731
    assert "rerun-sdk" not in names(project["dependencies"])
    assert names(project["optional-dependencies"]["viewer"]) == {"rerun-sdk"}
    pins = dict(line.split("==") for line in (ROOT / "docker" / "constraints.txt").read_text().splitlines()
                if line and not line.startswith("#"))
    assert names(project["dependencies"]) | {"rerun-sdk"} <= set(pins)
    for name, svc in _compose()["services"].items():
        if name == "router":
            continue
        assert svc["build"]["target"] == ("viewer" if name == "viewer" else "runtime"), name


def _volume(argv: list[str], runs: Path) -> list[str]:
    """A service's arguments with the `runs` volume where this test keeps it."""
    return [str(runs) + a[len(VOLUME):] if a == VOLUME or a.startswith(VOLUME + "/") else a for a in argv]


@pytest.fixture
def compose_host():
    """A network namespace standing in for the compose network: loopback only,
    and an /etc/hosts (``ip netns exec`` mounts /etc/netns/<ns>/hosts) naming every service."""
    why = namespaces_possible()
    if why is not None:
        pytest.skip(why)
    ns = f"swlc{os.getpid() % 100000}"
    etc = Path("/etc/netns") / ns
    services = " ".join(_compose()["services"])
    try:
        ip("netns", "add", ns)
        ip("-n", ns, "link", "set", "lo", "up")
        etc.mkdir(parents=True, exist_ok=True)
        (etc / "hosts").write_text(f"127.0.0.1 localhost {services}\n")
        yield ns
    finally:
        ip("netns", "del", ns, check=False)
        for f in etc.glob("*"):
            f.unlink()
        if etc.exists():
            etc.rmdir()


def _stop(procs: dict[str, subprocess.Popen]) -> None:
    for p in procs.values():
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
    for p in procs.values():
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def test_the_compose_demo_runs_from_up_to_a_summary_and_a_recording(compose_host, tmp_path):
    import rerun.chunk as rc

    services = _compose()["services"]
    runs = tmp_path / "runs"
    runs.mkdir()
    logs = tmp_path / "logs"
    logs.mkdir()
    image_env = {"CI": "true", "PYTHONUNBUFFERED": "1"}  # the Dockerfile's ENV

    def start(name: str, argv: list[str]) -> subprocess.Popen:
        env = {**os.environ, "PYTHONPATH": str(ROOT), **image_env, **services[name].get("environment", {})}
        return run_in(compose_host, argv, logs / f"{name}.log", env)

    certs = start("certs", [*SWARMLOC, *_volume(services["certs"]["command"], runs)])
    assert certs.wait(timeout=60) == 0, (logs / "certs.log").read_text()
    # zenohd's stand-in, on the repository's config (its paths under the volume, as mounted).
    router_argv = services["router"]["command"]
    config = tmp_path / "zenohd.json5"
    config.write_text(_volume_in_text((ROOT / "docker" / "zenohd.json5").read_text(), runs))
    assert router_argv == ["--config", ZENOHD_CONFIG, "--no-multicast-scouting"]  # scouting is off in the config too
    procs = {"router": start("router", [*SWARMLOC, "router", "--allow-remote", "--zenoh-config", str(config)])}
    try:
        order = ["collector", "viewer", "simhub", *[n for n in services if n.startswith("agent-")]]
        for name in order:
            procs[name] = start(name, [*SWARMLOC, *_volume(services[name]["command"], runs)])
        # An agent's health check, as compose runs it, while the team is up.
        test = services["agent-r1"]["healthcheck"]["test"]
        deadline = time.monotonic() + 60
        while True:
            health = subprocess.run(["ip", "netns", "exec", compose_host, *SWARMLOC, *_volume(test[2:], runs)],
                                    capture_output=True, text=True, env={**os.environ, **image_env})
            if health.returncode == 0 or time.monotonic() > deadline:
                break
        assert health.returncode == 0, health.stderr
        # `docker compose up --exit-code-from collector`: the demo ends when the collector does.
        code = procs["collector"].wait(timeout=300)
        log = (logs / "collector.log").read_text()
        assert code == 0, log
        for name in ("simhub", "viewer", *order[3:]):
            assert procs[name].wait(timeout=30) == 0, (logs / f"{name}.log").read_text()
    finally:
        _stop(procs)
    out = runs / "compose"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failures"] == [] and summary["n_robots"] == 5 and summary["n_steps"] == 1000
    assert "| DE-EKF |" in log and f"run folder: {out}" in log
    # The images have no matplotlib: the collector is told to draw no plots, and says nothing of them.
    assert not (out / "plots").exists() and "matplotlib" not in log and "plots" not in log
    # Lockstep, so the containers' run is the in-process reference of its seed.
    hub = build_parser().parse_args(services["simhub"]["command"])
    got = read_states(out / "estimates" / "de-ekf.csv", 1000, 5)
    ref = run_de_ekf(simulate(ScenarioConfig(p=hub.cfg_p, landmarks=hub.cfg_landmarks), hub.seed)).states
    assert np.allclose(got, ref, atol=1e-9)
    assert all(summary["agents"][f"r{i}"] is not None for i in range(1, 6))
    viewer = json.loads((out / "viewer.json").read_text())
    assert viewer["logged_estimates"] == 5000 and viewer["recording_bytes"]["optimized"] > 0
    (entry,) = rc.RrdReader(out / "recording.rrd").recordings()
    assert entry.application_id == "swarmloc"
    assert "every interface" in (logs / "viewer.log").read_text()  # published from the container


def _volume_in_text(text: str, runs: Path) -> str:
    return text.replace(f'"{VOLUME}/', f'"{runs}/')

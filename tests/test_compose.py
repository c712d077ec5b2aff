"""docker-compose.yml, checked statically (no Docker engine here).

The same topology (one router, every process its client) runs for real in
tests/test_swarm.py::test_router_mode_gives_the_same_estimates.
"""

from __future__ import annotations

import json
import re
from importlib.metadata import version
from pathlib import Path

import yaml

from protocol.ids import team_ids
from swarmloc.cli import build_parser, main

ROOT = Path(__file__).resolve().parent.parent


def _compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def test_services_and_commands_parse_with_our_own_cli(tmp_path):
    """Every service takes its Zenoh settings from the file the certs service writes;
    those files, written here by the same command, put everyone behind the router."""
    services = _compose()["services"]
    agents = {name: s for name, s in services.items() if name.startswith("agent-")}
    assert set(services) == {"certs", "router", "simhub", *agents}
    parser = build_parser()
    certs = parser.parse_args(services["certs"]["command"])
    assert certs.command == "certs" and certs.router == "tls/router:7447" and certs.allow_remote
    folder = Path(certs.out)
    hub = parser.parse_args(services["simhub"]["command"])
    assert hub.command == "simhub" and hub.zenoh_config == folder / "simhub.json5"
    team = team_ids(hub.cfg_robots or 5)
    assert certs.robot_ids.split(",") == list(team)
    ids = []
    for name, svc in agents.items():
        args = parser.parse_args(svc["command"])
        assert args.command == "agent" and name == f"agent-{args.id}"
        assert args.seed == hub.seed
        assert args.zenoh_config == folder / f"{args.id}.json5" and not args.connect and args.mode is None
        assert svc["depends_on"]["certs"] == {"condition": "service_completed_successfully"}
        ids.append(args.id)
    assert sorted(ids) == sorted(team)
    router = services["router"]["command"]
    assert router[router.index("--config") + 1] == str(folder / "router.json5")

    # What the certs service writes, written here by the same command line into tmp_path.
    argv = services["certs"]["command"]
    argv = [*argv[:argv.index("--out") + 1], str(tmp_path), *argv[argv.index("--out") + 2:]]
    assert main(argv) == 0
    conf = {p.stem: json.loads(p.read_text()) for p in tmp_path.glob("*.json5")}
    assert conf["router"]["mode"] == "router" and conf["router"]["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    for name in ("simhub", *team):
        assert conf[name]["mode"] == "client" and conf[name]["connect"]["endpoints"] == ["tls/router:7447"]
        tls = conf[name]["transport"]["link"]["tls"]
        assert tls["enable_mtls"] and Path(tls["connect_certificate"]).name == f"{name}.pem"


def test_router_is_pinned_private_and_quiet():
    router = _compose()["services"]["router"]
    image, tag = router["image"].rsplit(":", 1)
    assert image == "eclipse/zenoh" and tag != "latest"
    # The same minor version as the zenoh our processes speak.
    assert tag.split(".")[:2] == version("eclipse-zenoh").split(".")[:2]
    assert "--no-multicast-scouting" in router["command"]
    assert router["depends_on"]["certs"] == {"condition": "service_completed_successfully"}
    for mapping in router["ports"]:
        assert mapping.startswith("127.0.0.1:"), mapping


def test_dockerfile_copies_what_exists():
    compose = _compose()
    assert compose["services"]["simhub"]["build"] == "."
    text = (ROOT / "Dockerfile").read_text()
    for src in re.findall(r"^COPY (\S+)", text, flags=re.M):
        for part in src.split():
            assert (ROOT / part).exists(), part
    assert "USER " in text  # not root

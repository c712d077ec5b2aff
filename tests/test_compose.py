"""docker-compose.yml, checked statically (no Docker engine here).

The same topology (one router, every process its client) runs for real in
tests/test_swarm.py::test_router_mode_gives_the_same_estimates.
"""

from __future__ import annotations

import re
from importlib.metadata import version
from pathlib import Path

import yaml

from protocol.ids import team_ids
from swarmloc.cli import build_parser

ROOT = Path(__file__).resolve().parent.parent


def _compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def test_services_and_commands_parse_with_our_own_cli():
    services = _compose()["services"]
    agents = {name: s for name, s in services.items() if name.startswith("agent-")}
    assert set(services) == {"router", "simhub", *agents}
    parser = build_parser()
    hub = parser.parse_args(services["simhub"]["command"])
    assert hub.command == "simhub" and hub.mode == "client"
    team = team_ids(hub.cfg_robots or 5)
    ids = []
    for name, svc in agents.items():
        args = parser.parse_args(svc["command"])
        assert args.command == "agent" and name == f"agent-{args.id}"
        assert args.seed == hub.seed
        assert args.mode == "client" and args.connect == ["tcp/router:7447"]
        ids.append(args.id)
    assert sorted(ids) == sorted(team)
    assert hub.connect == ["tcp/router:7447"]


def test_router_is_pinned_private_and_quiet():
    router = _compose()["services"]["router"]
    image, tag = router["image"].rsplit(":", 1)
    assert image == "eclipse/zenoh" and tag != "latest"
    # The same minor version as the zenoh our processes speak.
    assert tag.split(".")[:2] == version("eclipse-zenoh").split(".")[:2]
    assert "--no-multicast-scouting" in router["command"]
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

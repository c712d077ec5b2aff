"""A run's network, secured: certificates and one Zenoh config file per process.

``secure_topology`` turns a planned topology (``swarmloc.launch.topology``)
into the same links over mutual TLS with access control
(``protocol.security``): a new CA in ``<run>/security``, a certificate per
process, and ``<run>/security/<name>.json5``, the whole Zenoh config of that
process. Children get only ``--zenoh-config`` that file, as a process
started by hand or by compose would.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

from protocol.keys import Keys
from protocol.ids import SIMHUB
from protocol.security import ROUTER, Credentials, check_names, identity_entry, secure_entries, tls_endpoint
from protocol.session import (LOOPBACK_HOSTS, NetError, ZenohOptions, default_listen, endpoint_host_port,
                              write_config_file)
from swarmloc.launch.pki import LOOPBACK_NAMES, make_team_credentials, subject_name
from swarmloc.launch.topology import Topology, plan_topology

SECURITY_FOLDER = "security"


def secure_options(opts: ZenohOptions, creds: Credentials, keys: Keys, robots: tuple[str, ...],
                   role: str | None = None) -> ZenohOptions:
    """The same session over TLS, with mutual authentication and the team's access control; ``role``, if given,
    named in it as its holder (``protocol.security.check_identity``)."""
    listen = opts.listen or default_listen(opts.mode)
    named = identity_entry(role, keys.team) if role is not None else {}
    return replace(opts, listen=tuple(map(tls_endpoint, listen)), connect=tuple(map(tls_endpoint, opts.connect)),
                   extra={**opts.extra, **secure_entries(creds, keys, robots), **named})


def write_team_configs(folder: Path, options: dict[str, ZenohOptions], keys: Keys, robots: tuple[str, ...],
                       hosts: tuple[str, ...] = LOOPBACK_NAMES) -> dict[str, ZenohOptions]:
    """Certificates for every named process, and its config file; the options that load each file."""
    creds = make_team_credentials(folder, options, hosts)
    out = {}
    for name, opts in options.items():
        path = write_config_file(secure_options(opts, creds[name], keys, robots, name), folder / f"{name}.json5")
        out[name] = ZenohOptions(mode=None, config_file=path, allow_remote=opts.allow_remote)
    return out


def secure_topology(topology: Topology, folder: Path, keys: Keys, robots: tuple[str, ...]) -> Topology:
    """``topology`` over mutual TLS with access control, its files in ``folder``."""
    robots = check_names(robots)
    names: dict[str, ZenohOptions] = {"launcher": topology.launcher, SIMHUB: topology.simhub,
                                      **topology.agents}
    if topology.router is not None:
        names[ROUTER] = topology.router
    if topology.viewer is not None:
        names["viewer"] = topology.viewer
    files = write_team_configs(folder, names, keys, robots)
    return Topology(files["launcher"], files.get(ROUTER), files[SIMHUB], files.get("viewer"),
                    {r: files[r] for r in topology.agents}, [tls_endpoint(e) for e in topology.client_endpoints],
                    router_listen=tuple(map(tls_endpoint, topology.router.listen)) if topology.router else ())


def plan_network(team: tuple[str, ...], router: bool, viewer: bool, out: Path, keys: Keys,
                 insecure: bool) -> tuple[Topology, dict[str, Any]]:
    """Every process's Zenoh options for one run, secure unless ``insecure``;
    and what ``run.json`` says of it."""
    topology = plan_topology(team, router, viewer=viewer)
    if insecure:
        return topology, {"tls": False, "mutual_authentication": False, "access_control": False,
                          "insecure": True}
    folder = out / SECURITY_FOLDER
    return secure_topology(topology, folder, keys, team), {
        "tls": True, "mutual_authentication": True, "access_control": True, "insecure": False,
        "certificates": str(folder), "ca": str(folder / "ca.pem")}


def deployment_configs(folder: Path, keys: Keys, robots: tuple[str, ...], router_endpoint: str,
                       hosts: tuple[str, ...], allow_remote: bool) -> dict[str, Path]:
    """A team's files for processes started by hand or by compose, around one
    router at ``router_endpoint`` (``tls/<host>:<port>``): a new CA, a
    certificate and a config file for the router, the simhub, the launcher,
    the viewer and each robot. The router listens on that port on every
    interface with ``allow_remote`` (as in a container), else on loopback."""
    robots = check_names(robots)
    try:
        endpoint_host_port(router_endpoint)
    except NetError:
        raise NetError(f"--router {router_endpoint!r} is not an endpoint: use e.g. tls/10.0.0.5:7447") from None
    endpoint = tls_endpoint(router_endpoint)  # tcp/ is taken as tls/: a team's links are all TLS
    host, port = endpoint_host_port(endpoint)
    for flag, name in (("--router", host), *(("--host", h) for h in hosts)):
        try:
            subject_name(name)  # before anything is written: every certificate will name it
        except ValueError as exc:
            raise NetError(f"{flag} {exc}") from None
    if host not in LOOPBACK_HOSTS and not allow_remote:
        raise NetError(f"the router at {endpoint} is to be reached beyond loopback, but it would listen on "
                       f"127.0.0.1 only: add --allow-remote")
    listen = f"tls/{'0.0.0.0' if allow_remote else '127.0.0.1'}:{port}"
    client = ZenohOptions("client", (), (endpoint,), allow_remote=allow_remote)
    options = {ROUTER: ZenohOptions("router", (listen,), (), allow_remote=allow_remote), SIMHUB: client,
               "launcher": client, "viewer": client, **{r: client for r in robots}}
    files = write_team_configs(folder, options, keys, robots, tuple(dict.fromkeys((*LOOPBACK_NAMES, host, *hosts))))
    return {name: opts.config_file for name, opts in files.items() if opts.config_file is not None}

"""Who connects to whom: every process's Zenoh options for one run.

Peer mode (default): every process listens on its own free loopback port
and connects to all the others, a full mesh with no router. Router mode:
one router, and every other process is its client.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from protocol.session import ZenohOptions, free_ports, loopback


@dataclass
class Topology:
    launcher: ZenohOptions
    router: ZenohOptions | None
    simhub: ZenohOptions
    viewer: ZenohOptions | None  # None: no viewer runs
    agents: dict[str, ZenohOptions]
    client_endpoints: list[str] = field(default_factory=list)
    router_listen: tuple[str, ...] = ()  # where the router listens, if one runs


def plan_topology(team: tuple[str, ...], router: bool, viewer: bool = True) -> Topology:
    """Every process's Zenoh options. Peers form a full mesh over loopback: each
    listens on a port of its own and connects to every other process's, and
    only to processes that run (a peer retries an endpoint nobody listens on)."""
    if router:
        (port,) = free_ports(1)
        ep = loopback(port)
        client = ZenohOptions("client", (), (ep,))
        return Topology(client, ZenohOptions("router", (ep,), ()), client, client if viewer else None,
                        {r: client for r in team}, [ep], (ep,))
    names = ["launcher", "simhub", *(["viewer"] if viewer else []), *team]
    eps = dict(zip(names, (loopback(p) for p in free_ports(len(names))), strict=True))

    def peer(name: str) -> ZenohOptions:
        return ZenohOptions("peer", (eps[name],), tuple(e for other, e in eps.items() if other != name))

    return Topology(peer("launcher"), None, peer("simhub"), peer("viewer") if viewer else None,
                    {r: peer(r) for r in team}, [eps["launcher"]])

"""Who may publish what: Zenoh's TLS and access-control settings for one team.

Every process of a secure team holds a certificate signed by the team's
certificate authority; its common name is its role: a robot's id, or one of
``SERVICE_NAMES``. Every link is TLS with mutual authentication, so a process
without such a certificate cannot join at all. Each Zenoh node then applies
the same access-control policy to what it receives (ingress), keyed by the
certificate of the process it receives it from:

- robot ``<id>`` publishes only its own keys (``robot/<id>/estimate``,
  ``ready``, ``duty``, ``anchor``), belief traffic that names it as sender
  (``robot/*/belief/request/<id>``, ``robot/*/belief/reply/<id>``), and its
  own liveliness token;
- the simhub (or a sensor bridge holding its certificate) publishes the clock
  and every robot's inputs and truth, and its token;
- an observer (``launcher``, ``viewer``) publishes nothing but its token;
- the router forwards what the others sent it, checked by the router itself
  on the way in.

Everyone may subscribe and query anywhere under the team's prefix. A default
of deny covers the rest, declarations included, which is why the policy
allows them explicitly. These are plain settings (``dict``); the keys and
certificates come from ``swarmloc.launch.pki``.
"""

from __future__ import annotations

import base64
import binascii
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from protocol.ids import SIMHUB, validate_robot_id
from protocol.keys import Keys, Leaf

ROUTER = "router"
OBSERVER_NAMES = ("launcher", "viewer")
SERVICE_NAMES = (SIMHUB, ROUTER, *OBSERVER_NAMES)
# What the simhub publishes for each robot.
SIMHUB_LEAVES = (Leaf.PRIOR, Leaf.SENSORS, Leaf.ODOM, Leaf.DETECTION, Leaf.TRUTH)
# What a robot's agent publishes on its own keys.
AGENT_LEAVES = (Leaf.ESTIMATE, Leaf.READY, Leaf.DUTY, Leaf.ANCHOR)
_DECLARATIONS = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "query", "reply",
                 "declare_queryable"]


class SecurityError(ValueError):
    """A team that cannot be secured as asked (e.g. a robot named like a service)."""


@dataclass(frozen=True)
class Credentials:
    """One process's files: the team's CA certificate, its own certificate and private key (PEM)."""

    ca: Path
    cert: Path
    key: Path


def check_names(robots: Iterable[str]) -> tuple[str, ...]:
    """The robot ids, valid and distinct from the services' names (a certificate's name is its role)."""
    robots = tuple(validate_robot_id(r) for r in robots)
    clash = sorted(set(robots) & set(SERVICE_NAMES))
    if clash:
        raise SecurityError(f"robot id {clash[0]!r} is the name of a service ({', '.join(SERVICE_NAMES)}): "
                            "rename the robot")
    return robots


def tls_link(creds: Credentials) -> dict[str, Any]:
    """Zenoh's ``transport/link/tls``: mutual TLS, the name on the peer's certificate checked."""
    return {
        "root_ca_certificate": str(creds.ca),
        "enable_mtls": True,
        "listen_certificate": str(creds.cert),
        "listen_private_key": str(creds.key),
        "connect_certificate": str(creds.cert),
        "connect_private_key": str(creds.key),
        "verify_name_on_connect": True,
    }


def _rule(rule_id: str, messages: list[str], key_exprs: list[str], flows: tuple[str, ...] = ("ingress",)) -> dict:
    return {"id": rule_id, "messages": messages, "flows": list(flows), "permission": "allow", "key_exprs": key_exprs}


def access_control(keys: Keys, robots: Iterable[str]) -> dict[str, Any]:
    """Zenoh's ``access_control`` for a team of ``robots``: the policy above."""
    robots = check_names(robots)
    p = keys.prefix
    rules = [
        _rule("declarations", _DECLARATIONS, [f"{p}/**"], ("ingress", "egress")),
        _rule("sending", ["put", "delete", "liveliness_token"], [f"{p}/**"], ("egress",)),
        _rule("simhub", ["put"], [keys.clock, *(keys.all_robots(leaf) for leaf in SIMHUB_LEAVES)]),
        _rule("simhub-token", ["liveliness_token"], [keys.alive_simhub]),
        _rule("router", ["put", "delete", "liveliness_token"], [f"{p}/**"]),
    ]
    subjects = [{"id": "members", "cert_common_names": [*robots, *SERVICE_NAMES]},
                {"id": SIMHUB, "cert_common_names": [SIMHUB]}, {"id": ROUTER, "cert_common_names": [ROUTER]}]
    policies = [{"id": "members", "rules": ["declarations", "sending"], "subjects": ["members"]},
                {"id": SIMHUB, "rules": ["simhub", "simhub-token"], "subjects": [SIMHUB]},
                {"id": ROUTER, "rules": ["router"], "subjects": [ROUTER]}]
    for name in OBSERVER_NAMES:
        rules.append(_rule(f"{name}-token", ["liveliness_token"], [keys.alive_observer(name)]))
        subjects.append({"id": name, "cert_common_names": [name]})
        policies.append({"id": name, "rules": [f"{name}-token"], "subjects": [name]})
    for r in robots:
        rules.append(_rule(f"robot-{r}", ["put"], [*(keys.robot(r, leaf) for leaf in AGENT_LEAVES),
                                                   *(f"{p}/robot/*/{leaf}/{r}" for leaf in Leaf.FROM_SENDER)]))
        rules.append(_rule(f"robot-{r}-token", ["liveliness_token"], [keys.alive_agent(r)]))
        subjects.append({"id": f"robot-{r}", "cert_common_names": [r]})
        policies.append({"id": f"robot-{r}", "rules": [f"robot-{r}", f"robot-{r}-token"], "subjects": [f"robot-{r}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def secure_entries(creds: Credentials, keys: Keys, robots: Iterable[str]) -> dict[str, Any]:
    """The Zenoh settings (key path -> value) that make a session part of a secure team."""
    return {"transport/link/tls": tls_link(creds), "transport/link/protocols": ["tls"],
            "access_control": access_control(keys, robots)}


# Where a config file that ``swarmloc certs`` (or a swarm) wrote says whose it is: Zenoh keeps ``metadata`` as given.
IDENTITY_KEY = "metadata"


def identity_entry(role: str, team: str) -> dict[str, Any]:
    """The Zenoh setting that names the holder of a config file and its team, for ``check_identity``."""
    return {IDENTITY_KEY: {"swarmloc": {"role": role, "team": team}}}


def check_identity(metadata: Any, role: str, team: str | None, config_file: Path) -> None:
    """SecurityError if a config file written for another process or team is used by ``role`` of ``team``: its
    certificate would be another's, and the router's access control would drop all it sends, in silence.
    A config file that names no holder (written by hand) is taken as it is."""
    ours = metadata.get("swarmloc") if isinstance(metadata, dict) else None
    if not isinstance(ours, dict):
        return
    if ours.get("role") != role:
        raise SecurityError(f"{config_file} is the config file of {ours.get('role')!r}, not of {role!r}: "
                            f"start {role} with its own (its certificate is in its name)")
    if team is not None and ours.get("team") != team:
        raise SecurityError(f"{config_file} is for team {ours.get('team')!r}, not {team!r}: give --team "
                            f"{ours.get('team')} or the config file of team {team}")


# The certificate's subject, in its DER encoding (X.509, RFC 5280): Certificate is a SEQUENCE whose first
# element, the TBSCertificate, holds [0] version (optional), serial, signature, issuer, validity, subject, ...
_VERSION_TAG = 0xA0
_SUBJECT_INDEX = 4  # after the version: serial, signature, issuer, validity, subject
_OID_TAG = 0x06
_COMMON_NAME_OID = bytes([0x55, 0x04, 0x03])  # 2.5.4.3
_PEM_CERTIFICATE = re.compile(r"-----BEGIN CERTIFICATE-----(.*?)-----END CERTIFICATE-----", re.S)


def _der_elements(der: bytes, start: int, end: int) -> list[tuple[int, int, int]]:
    """The DER elements between ``start`` and ``end``: (tag, where the content starts, where it ends)."""
    out = []
    at = start
    while at < end:
        tag, size = der[at], der[at + 1]
        at += 2
        if size & 0x80:  # long form: the next (size & 0x7f) bytes hold the length
            n = size & 0x7F
            size = int.from_bytes(der[at:at + n], "big")
            at += n
        if at + size > end:
            raise ValueError("a DER element runs past its parent")
        out.append((tag, at, at + size))
        at += size
    return out


def certificate_common_name(pem_text: str) -> str | None:
    """The subject's common name of the first certificate in PEM text, or None
    if there is no certificate or it names none."""
    found = _PEM_CERTIFICATE.search(pem_text)
    if found is None:
        return None
    try:
        der = base64.b64decode("".join(found.group(1).split()), validate=True)
        (_, cert_start, cert_end), *_ = _der_elements(der, 0, len(der))
        (_, tbs_start, tbs_end), *_ = _der_elements(der, cert_start, cert_end)
        fields = _der_elements(der, tbs_start, tbs_end)
        if fields and fields[0][0] == _VERSION_TAG:
            fields = fields[1:]
        _, subject_start, subject_end = fields[_SUBJECT_INDEX]
        for _, rdn_start, rdn_end in _der_elements(der, subject_start, subject_end):  # SET of attributes
            for _, attr_start, attr_end in _der_elements(der, rdn_start, rdn_end):  # SEQUENCE {OID, value}
                (tag, oid_start, oid_end), (_, value_start, value_end) = _der_elements(der, attr_start, attr_end)[:2]
                if tag == _OID_TAG and der[oid_start:oid_end] == _COMMON_NAME_OID:
                    return der[value_start:value_end].decode("utf-8")
    except (ValueError, IndexError, binascii.Error):  # not a certificate this reads: Zenoh will say
        return None
    return None


def check_certificate_holder(tls: Any, role: str, config_file: Path) -> None:
    """SecurityError if a config file names another holder's certificate for ``role``: a certificate's common
    name is its holder's role, which the access control trusts, so all that ``role`` sends would be dropped, in
    silence. A file that cannot be read, or is no certificate, is left to Zenoh."""
    for name in ("connect_certificate", "listen_certificate"):
        path = tls.get(name) if isinstance(tls, dict) else None
        if not path:
            continue
        try:
            holder = certificate_common_name(Path(path).read_text())
        except (OSError, UnicodeDecodeError):
            continue
        if holder is not None and holder != role:
            raise SecurityError(f"{config_file} names {name} {path}, whose common name is {holder!r}, not "
                                f"{role!r}: that is {holder}'s certificate, and the team's access control would "
                                f"drop all that {role} sends")


def tls_endpoint(endpoint: str) -> str:
    """``tcp/host:port`` as ``tls/host:port``; other endpoints as they are."""
    proto, sep, rest = endpoint.partition("/")
    return f"tls/{rest}" if sep and proto == "tcp" else endpoint

"""A secure run: mutual TLS with a CA of the run's own, and access control by certificate.

The attacks are real processes' sessions joined to a running swarm: one
holds no certificate of the run, one holds robot r2's. Lockstep runs under
attack must give the estimates of the in-process reference, bit for bit
(within 1e-9), and exit 0.
"""

from __future__ import annotations

import base64
import json
import os
import stat
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from protocol.keys import Keys
from protocol.messages import Anchor, Belief, Estimate, Sensors
from protocol.security import Credentials, SecurityError, access_control, certificate_common_name, check_names
from protocol.session import ZenohOptions, open_session
from simhub.config import ScenarioConfig
from simhub.scenario import simulate
from swarmloc.eval.methods import run_de_ekf
from swarmloc.launch.secure import secure_options
from tests.conftest import SWARMLOC, wait_for_step
from tests.test_swarm import read_states

STEPS, ROBOTS, SEED, P = 1500, 5, 6, 0.5
TEAM = tuple(f"r{i}" for i in range(1, ROBOTS + 1))
EYE = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)


def member(out: Path, name: str) -> ZenohOptions:
    """A session that holds ``name``'s certificate of the run in ``out``, connected to every process."""
    run = json.loads((out / "run.json").read_text())
    sec = out / "security"
    return secure_options(ZenohOptions("peer", (), tuple(run["zenoh"]["connect_endpoints_for_clients"])), Credentials(sec / "ca.pem", sec / f"{name}.pem", sec / f"{name}.key"),
                          Keys("team"), TEAM)


def reference() -> np.ndarray:
    return run_de_ekf(simulate(ScenarioConfig(steps=STEPS, p=P), SEED)).states


def finished(p: subprocess.Popen, out: Path) -> np.ndarray:
    _, stderr = p.communicate(timeout=180)
    assert p.returncode == 0, stderr
    return read_states(out / "estimates" / "de-ekf.csv", STEPS, ROBOTS)


def test_every_run_has_its_own_ca_and_private_keys_only_their_owner_reads(runs, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for out in (a, b):
        r = runs.run(out, "--robots", "3", "--steps", "40")
        assert r.returncode == 0, r.stderr
    sec = json.loads((a / "run.json").read_text())["security"]
    assert sec["tls"] and sec["mutual_authentication"] and sec["access_control"] and not sec["insecure"]
    folder = a / "security"
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    names = {"launcher", "simhub", "r1", "r2", "r3"}
    assert {p.stem for p in folder.glob("*.key")} == names and not (folder / "ca.key").exists()
    for key in folder.glob("*.key"):
        assert stat.S_IMODE(key.stat().st_mode) == 0o600
    assert (a / "security" / "ca.pem").read_bytes() != (b / "security" / "ca.pem").read_bytes()
    for name in names:  # each process was given its config file, and nothing else of Zenoh's
        conf = json.loads((folder / f"{name}.json5").read_text())
        assert conf["transport"]["link"]["tls"]["enable_mtls"] is True
        assert conf["access_control"]["default_permission"] == "deny"
        assert all(e.startswith("tls/127.0.0.1:") for e in conf["listen"]["endpoints"])
    argv = json.loads((a / "run.json").read_text())["processes"]
    assert "agent-r1" in argv


def test_insecure_runs_plain_and_says_so(runs, tmp_path):
    r = runs.run(tmp_path / "run", "--robots", "3", "--steps", "40", "--insecure")
    assert r.returncode == 0, r.stderr
    sec = json.loads((tmp_path / "run" / "run.json").read_text())["security"]
    assert sec == {"tls": False, "mutual_authentication": False, "access_control": False, "insecure": True}
    assert not (tmp_path / "run" / "security").exists()


def test_a_robot_named_like_a_service_cannot_be_secured():
    with pytest.raises(SecurityError, match="'simhub' is the name of a service"):
        check_names(["r1", "simhub"])
    r = subprocess.run([*SWARMLOC, "swarm", "--robot-ids", "r1,router", "--steps", "10", "--quiet"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and len(r.stderr.strip().splitlines()) == 1 and "name of a service" in r.stderr


def test_the_policy_lets_each_robot_publish_only_its_own_keys():
    acl = access_control(Keys("team"), ["r1", "r2"])
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["robot-r2"]["key_exprs"] == [
        "swarmloc/team/robot/r2/estimate", "swarmloc/team/robot/r2/ready", "swarmloc/team/robot/r2/duty",
        "swarmloc/team/robot/r2/anchor", "swarmloc/team/robot/*/belief/request/r2",
        "swarmloc/team/robot/*/belief/reply/r2"]
    assert rules["robot-r2"]["flows"] == ["ingress"]
    assert {"swarmloc/team/robot/*/sensors", "swarmloc/team/clock"} <= set(rules["simhub"]["key_exprs"])
    policy = {p["id"]: p for p in acl["policies"]}
    assert policy["robot-r2"]["rules"] == ["robot-r2", "robot-r2-token"]
    assert acl["default_permission"] == "deny"


def test_a_certificates_common_name_is_read_as_the_cryptography_package_reads_it(tmp_path):
    """The holder check reads a certificate's subject without importing a crypto
    package (17 MB an agent): against cryptography's reading, on the certificates
    swarmloc certs writes and on one a CA of one's own might issue (RSA, several
    attributes, the CN among them)."""
    import datetime

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import rsa
    from cryptography.x509.oid import NameOID

    team = tmp_path / "team"
    assert subprocess.run([*SWARMLOC, "certs", "--out", str(team), "--robot-ids", "r1,field-robot-2"],
                          capture_output=True, timeout=60).returncode == 0
    key = rsa.generate_private_key(public_exponent=65537, key_size=2048)
    name = x509.Name([x509.NameAttribute(NameOID.COUNTRY_NAME, "DE"), x509.NameAttribute(NameOID.ORGANIZATION_NAME,
                      "Lab Robots"), x509.NameAttribute(NameOID.COMMON_NAME, "r7"),
                      x509.NameAttribute(NameOID.EMAIL_ADDRESS, "lab@example.org")])
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now)
            .not_valid_after(now + datetime.timedelta(days=1)).sign(key, hashes.SHA256()))
    (team / "own.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    pems = sorted(team.glob("*.pem"))
    assert len(pems) == 8  # ca, own, the two robots, simhub, router, launcher, viewer
    for pem in pems:
        theirs = x509.load_pem_x509_certificate(pem.read_bytes()).subject
        assert certificate_common_name(pem.read_text()) == theirs.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
    assert certificate_common_name((team / "own.pem").read_text()) == "r7"
    der = base64.b64decode("".join((team / "r1.pem").read_text().splitlines()[1:-1]))

    def pem(data: bytes) -> str:
        return f"-----BEGIN CERTIFICATE-----\n{base64.b64encode(data).decode()}\n-----END CERTIFICATE-----\n"

    assert certificate_common_name(pem(der)) == "r1"
    for broken in ("", "not a certificate", pem(der[:40]), pem(der[:-20]), pem(der[20:]), pem(b"\x30\x82")):
        assert certificate_common_name(broken) is None


def _publish_for(session, items: list[tuple[str, bytes]], duration_s: float) -> None:
    pubs = [(session.declare_publisher(k), raw) for k, raw in items]
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        for pub, raw in pubs:
            pub.put(raw)
        time.sleep(0.01)


def _forgeries(k: Keys, step: int) -> list[tuple[str, bytes]]:
    """Messages of r3's, of the simhub's and of r1's, each on the key its real sender uses."""
    belief = Belief("r3", 0.05 * step, step, "r1", 0.5, 0.03, 0.0, 0.0, EYE)
    return [
        (k.belief_reply("r1", "r3"), belief.encode()),
        (k.belief_reply("r2", "r3"), belief.encode()),
        (k.sensors("r3"), Sensors("r3", 0.05 * (step + 2), step + 2, 9.0, 0.0, 0.05, (), 0.0).encode()),
        (k.estimate("r3"), Estimate("r3", 0.05 * step, step, 9.0, 9.0, 0.0, EYE).encode()),
        (k.anchor("r3"), Anchor("r3", 0.05 * step, step, 0, 9.0, 9.0).encode()),
        (k.estimate("r1"), Estimate("r1", 0.05 * step, step, 9.0, 9.0, 0.0, EYE).encode()),
    ]


def test_a_process_without_the_runs_certificate_cannot_join(runs, tmp_path):
    out = tmp_path / "run"
    p = runs.start(out, "--robots", str(ROBOTS), "--steps", str(STEPS), "--seed", str(SEED), "--p", str(P))
    wait_for_step(out, 100)
    endpoints = json.loads((out / "run.json").read_text())["zenoh"]["connect_endpoints_for_clients"]
    heard: list[str] = []
    k = Keys("team")
    # Over TLS trusting the run's CA but with no certificate, and over plain TCP.
    tls_only = ZenohOptions("peer", (), tuple(endpoints), extra={
        "transport/link/tls": {"root_ca_certificate": str(out / "security" / "ca.pem")}})
    plain = ZenohOptions("peer", (), tuple(e.replace("tls/", "tcp/", 1) for e in endpoints))
    for opts in (tls_only, plain):
        with open_session(opts) as s:
            import zenoh

            # What the simhub publishes every step, and the attacker does not.
            sub = s.declare_subscriber(k.all_robots("truth"), lambda sample: heard.append(str(sample.key_expr)))

            probe = s.declare_publisher(k.belief_reply("r1", "r3"), allowed_destination=zenoh.Locality.REMOTE)
            _publish_for(s, _forgeries(k, 200), 1.0)
            assert not probe.matching_status.matching
            sub.undeclare()
    assert heard == []
    got = finished(p, out)
    assert np.max(np.abs(got - reference())) <= 1e-9
    for r in TEAM:
        assert json.loads((out / "agents" / f"{r}.json").read_text())["rejected"] == 0


def test_a_holder_of_r2s_certificate_cannot_speak_for_another_robot(runs, tmp_path):
    out = tmp_path / "run"
    p = runs.start(out, "--robots", str(ROBOTS), "--steps", str(STEPS), "--seed", str(SEED), "--p", str(P))
    wait_for_step(out, 100)
    k = Keys("team")
    heard: list[str] = []
    step = json.loads((out / "status.json").read_text())["step"] + 2
    # What r2 may publish reaches r1: a Belief on r2's own reply key that names
    # another sender is delivered, then refused by r1 for its sender, and counted.
    own_key_wrong_sender = Belief("r3", 0.05 * step, step, "r1", 0.5, 0.03, 0.0, 0.0, EYE).encode()
    with open_session(member(out, "r2")) as s:
        sub = s.declare_subscriber(k.all_robots("truth"), lambda sample: heard.append(str(sample.key_expr)))
        control = s.declare_publisher(k.belief_reply("r1", "r2"))
        deadline = time.monotonic() + 20
        while not control.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.02)
        assert control.matching_status.matching  # a member: connected, and r1's subscriber seen
        _publish_for(s, _forgeries(k, step), 1.0)
        for _ in range(3):
            control.put(own_key_wrong_sender)
        time.sleep(0.3)
        sub.undeclare()
    assert heard  # a member may listen
    got = finished(p, out)
    assert np.max(np.abs(got - reference())) <= 1e-9
    r1 = json.loads((out / "agents" / "r1.json").read_text())
    assert r1["rejected"] == 3  # the control messages; none of the forgeries arrived
    log = (out / "logs" / "agent-r1.log").read_text()
    assert "refused (wrong-sender)" in log and "a belief from 'r3' on a key of 'r2'" in log
    assert r1["refused_by_kind"] == {"wrong-sender": 3} and r1["undecodable"] == 0
    for r in TEAM[1:]:
        assert json.loads((out / "agents" / f"{r}.json").read_text())["rejected"] == 0


def test_processes_started_by_hand_take_the_team_settings_from_their_config_files(tmp_path):
    """``swarmloc certs`` writes what compose and a user starting each process use."""
    from protocol.session import free_port

    sec = tmp_path / "security"
    port = free_port()
    r = subprocess.run([*SWARMLOC, "certs", "--out", str(sec), "--robot-ids", "r1,r2,r3",
                        "--router", f"tls/127.0.0.1:{port}"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    again = subprocess.run([*SWARMLOC, "certs", "--out", str(sec), "--robot-ids", "r1"], capture_output=True,
                           text=True, timeout=60)
    assert again.returncode == 1 and "already holds a CA" in again.stderr
    assert stat.S_IMODE((sec / "r1.key").stat().st_mode) == 0o600
    procs = []
    try:
        procs.append(subprocess.Popen([*SWARMLOC, "router", "--zenoh-config", str(sec / "router.json5")],
                                      stderr=subprocess.PIPE, text=True, start_new_session=True))
        common = ["--robots", "3", "--seed", "3"]
        simhub = subprocess.Popen([*SWARMLOC, "simhub", *common, "--steps", "400", "--lockstep", "--zenoh-config",
                                   str(sec / "simhub.json5")], stderr=subprocess.PIPE, text=True,
                                  start_new_session=True)
        procs.append(simhub)
        agents = [subprocess.Popen([*SWARMLOC, "agent", "--id", r, *common, "--zenoh-config", str(sec / f"{r}.json5"),
                                    "--report", str(tmp_path / f"{r}.json")], stderr=subprocess.PIPE, text=True,
                                   start_new_session=True) for r in ("r1", "r2", "r3")]
        procs += agents
        _, err = simhub.communicate(timeout=120)
        assert simhub.returncode == 0 and "done: 400 steps" in err, err
        for a in agents:
            a.communicate(timeout=30)
            assert a.returncode == 0
        fused = sum(json.loads((tmp_path / f"{r}.json").read_text())["fused"] for r in ("r1", "r2", "r3"))
        assert fused > 0  # beliefs flowed between the agents, through the router, over mutual TLS
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, 15)
                p.wait(timeout=10)

"""A certificate authority of one's own, and one certificate per process.

``swarmloc swarm`` makes a new CA for every run, in the run folder, so a
process of one run cannot join another. The CA's own key lives in memory
only: once the team's certificates are signed, no one can add a member. Keys are ECDSA P-256; private keys
are written readable by their owner only (0600, in a 0700 folder) and never
leave the folder. A certificate's common name is its holder's role
(``protocol.security``); its subject alternative names are the hosts it
serves on (loopback by default), which a connecting peer checks.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import re
from collections.abc import Iterable
from pathlib import Path

from protocol.security import Credentials

LOOPBACK_NAMES = ("127.0.0.1", "localhost")
CA_NAME = "swarmloc team CA"
VALID_FOR = datetime.timedelta(days=30)


def _write_private(path: Path, data: bytes) -> None:
    """Write ``data`` to a file that only its owner can read, created so (no window)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)  # also when the file was there before
        os.write(fd, data)
    finally:
        os.close(fd)


# A DNS name: labels of letters, digits and '-' (not at either end), joined by '.', 253 characters at most.
_DNS_NAME = re.compile(r"(?=.{1,253}$)[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
                       r"(?:\.[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*")


def subject_name(host: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | str:
    """A host as a certificate names it: an IP address (an IPv6 one in brackets or not), or a DNS name.
    ValueError if it is neither."""
    try:
        return ipaddress.ip_address(host.removeprefix("[").removesuffix("]"))
    except ValueError:
        pass
    if not _DNS_NAME.fullmatch(host):
        raise ValueError(f"{host!r} is neither a host name nor an address")
    return host


def _san(hosts: Iterable[str]) -> list:
    from cryptography import x509

    names = [subject_name(h) for h in hosts]
    return [x509.DNSName(n) if isinstance(n, str) else x509.IPAddress(n) for n in names]


def make_team_credentials(folder: Path, names: Iterable[str],
                          hosts: Iterable[str] = LOOPBACK_NAMES) -> dict[str, Credentials]:
    """A new CA in ``folder`` and a certificate for each of ``names``; every file's paths by name."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    now = datetime.datetime.now(datetime.timezone.utc)
    start, end = now - datetime.timedelta(minutes=5), now + VALID_FOR
    pem = serialization.Encoding.PEM

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, CA_NAME)])
    ca_cert = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
               .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
               .not_valid_before(start).not_valid_after(end)
               .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
               .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                            content_commitment=False, key_encipherment=False,
                                            data_encipherment=False, key_agreement=False, encipher_only=False,
                                            decipher_only=False), critical=True)
               .sign(ca_key, hashes.SHA256()))
    ca_path = folder / "ca.pem"
    ca_path.write_bytes(ca_cert.public_bytes(pem))  # the CA's own key is never written: no one can add a member
    san = x509.SubjectAlternativeName(_san(hosts))
    out = {}
    for name in names:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
                .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(start).not_valid_after(end)
                .add_extension(san, critical=False)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .sign(ca_key, hashes.SHA256()))
        creds = Credentials(ca_path, folder / f"{name}.pem", folder / f"{name}.key")
        creds.cert.write_bytes(cert.public_bytes(pem))
        _write_private(creds.key, key.private_bytes(pem, serialization.PrivateFormat.PKCS8,
                                                    serialization.NoEncryption()))
        out[name] = creds
    return out

"""Certificates and passwords for a secured bus, made with the openssl command line: a root CA,
one certificate per node signed by it (valid for localhost and 127.0.0.1), and a second CA that
nobody trusts, for the node that must be refused."""

from __future__ import annotations

import subprocess
from dataclasses import dataclass
from pathlib import Path

CURVE = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
NODE_EXTENSIONS = (
    "subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\nextendedKeyUsage=serverAuth,clientAuth\n"
)


@dataclass(frozen=True)
class NodeIdentity:
    certificate: Path
    private_key: Path

    def bus_options(self, root_ca: Path) -> list[str]:
        return [
            "--bus.tls-root-ca", str(root_ca),
            "--bus.tls-certificate", str(self.certificate),
            "--bus.tls-private-key", str(self.private_key),
        ]  # fmt: skip


def _openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True)


def make_ca(directory: Path, name: str) -> tuple[Path, Path]:
    """A self-signed root CA: (certificate, private key)."""
    cert, key = directory / f"{name}.pem", directory / f"{name}.key"
    _openssl("req", "-x509", *CURVE, "-days", "2", "-subj", f"/CN={name}", "-keyout", str(key), "-out", str(cert))
    return cert, key


def make_node(directory: Path, ca: tuple[Path, Path], name: str) -> NodeIdentity:
    """A node's certificate signed by `ca`, for both ends of a link (server and client auth)."""
    cert, key, request, extensions = (directory / f"{name}{ext}" for ext in (".pem", ".key", ".csr", ".ext"))
    _openssl("req", *CURVE, "-subj", f"/CN={name}", "-keyout", str(key), "-out", str(request))
    extensions.write_text(NODE_EXTENSIONS)
    ca_cert, ca_key = ca
    _openssl(
        "x509", "-req", "-in", str(request), "-CA", str(ca_cert), "-CAkey", str(ca_key), "-CAcreateserial",
        "-days", "2", "-extfile", str(extensions), "-out", str(cert),
    )  # fmt: skip
    return NodeIdentity(cert, key)


def write_users(directory: Path, users: dict[str, str]) -> tuple[Path, dict[str, Path]]:
    """Zenoh's usrpwd dictionary (user:password lines) and one password file per user."""
    dictionary = directory / "users.txt"
    dictionary.write_text("".join(f"{user}:{password}\n" for user, password in users.items()))
    files = {}
    for user, password in users.items():
        files[user] = directory / f"{user}.password"
        files[user].write_text(password + "\n")
    return dictionary, files

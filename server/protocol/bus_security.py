"""Who may join the bus: Zenoh's mutual TLS and user/password authentication, as config sections,
and why a node could not join, in words (Zenoh retries a refused link silently).

With TLS every link is encrypted and both ends show a certificate signed by the deployment's
root CA; a node without one, or with one from another CA, gets no link at all, so it can neither
command a robot nor read its state or cameras. User/password authentication (Zenoh's usrpwd)
refuses a link whose user and password are not in the listening node's users file. No Zenoh
import here: `server.cli --help` must load neither Zenoh nor MuJoCo.
"""

from __future__ import annotations

import contextlib
import socket
from dataclasses import dataclass
from pathlib import Path
from typing import Any

TLS_EPHEMERAL_LISTEN = "tls/localhost:0"  # a TLS node's gossip listener: never a plain-TCP door


class BusJoinError(ValueError):
    """A session could not be opened at all (a client with no router): what it tried and why."""


@dataclass
class BusSecurity:
    """Who may join: the TLS and user/password part of a BusConfig (which extends it)."""

    tls_root_ca: Path | None = None
    """Mutual TLS (docs/deployment.md): the root CA certificate that signs every node's. With it,
    use tls/ endpoints; a node's own free listening port is then tls/localhost:0."""
    tls_certificate: Path | None = None
    """Mutual TLS: this node's certificate (PEM), shown when it listens and when it connects."""
    tls_private_key: Path | None = None
    """Mutual TLS: this node's private key (PEM)."""
    user: str = ""
    """User/password authentication: this node's user (with --bus.password-file)."""
    password_file: Path | None = None
    """User/password authentication: a file holding this node's password (kept off the command line)."""
    users_file: Path | None = None
    """User/password authentication: the users this node accepts links from, one user:password a
    line (Zenoh's usrpwd dictionary); a node that listens needs it."""

    @property
    def tls(self) -> bool:
        return self.tls_root_ca is not None

    def check(self) -> None:
        """Clear errors for a half-given setup, before Zenoh turns it into a silent retry."""
        tls_files = (self.tls_root_ca, self.tls_certificate, self.tls_private_key)
        if any(tls_files) and not all(tls_files):
            raise ValueError("TLS needs all three of --bus.tls-root-ca, --bus.tls-certificate, --bus.tls-private-key")
        if bool(self.user) != (self.password_file is not None):
            raise ValueError("user/password authentication needs both --bus.user and --bus.password-file")
        for path in (*tls_files, self.password_file, self.users_file):
            if path is not None and not Path(path).is_file():
                raise ValueError(f"no such file: {path}")

    def password(self) -> str:
        assert self.password_file is not None
        password = Path(self.password_file).read_text().strip()
        if not password:
            raise ValueError(f"{self.password_file} is empty: it should hold this node's password")
        return password

    def zenoh_sections(self) -> dict[str, Any]:
        """The `transport` entries (link.tls, auth.usrpwd) this setup adds to a Zenoh config."""
        self.check()
        sections: dict[str, Any] = {}
        if self.tls:
            key, cert = str(self.tls_private_key), str(self.tls_certificate)
            sections["link"] = {
                "tls": {
                    "root_ca_certificate": str(self.tls_root_ca),
                    "listen_private_key": key,
                    "listen_certificate": cert,
                    "connect_private_key": key,
                    "connect_certificate": cert,
                    "enable_mtls": True,
                    "verify_name_on_connect": True,
                }
            }
        usrpwd: dict[str, str] = {}
        if self.user:
            usrpwd |= {"user": self.user, "password": self.password()}
        if self.users_file is not None:
            usrpwd["dictionary_file"] = str(self.users_file)
        if usrpwd:
            sections["auth"] = {"usrpwd": usrpwd}
        return sections


def why_no_link(endpoint: str, security: BusSecurity, timeout_s: float = 2.0) -> str:
    """Why a link to `endpoint` did not come up, as far as this side can tell: a TLS handshake
    with this node's own certificate names a certificate problem; a handshake (or TCP connect)
    that works leaves the peer's user/password check."""
    import ssl  # here: only a node that could not join needs it

    protocol, _, address = endpoint.partition("/")
    host, _, port_text = address.split("#")[0].rpartition(":")
    host = host.strip("[]")
    try:
        port = int(port_text)
    except ValueError:
        return f"{endpoint} is not an endpoint this check understands"
    try:
        raw = socket.create_connection((host, port), timeout=timeout_s)
    except OSError as error:
        return f"nothing answers at {host}:{port} ({error.strerror or error}): not started yet, or a firewall"
    with raw:
        if protocol != "tls":
            return (
                f"{host}:{port} accepts TCP but gave no Zenoh session: it refused this node's user and "
                "password (--bus.user, --bus.password-file), or it wants TLS (a tls/ endpoint)"
            )
        if not security.tls:
            return f"{endpoint} is a TLS endpoint and this node has no TLS setup (--bus.tls-root-ca, ...)"
        context = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
        context.load_verify_locations(str(security.tls_root_ca))
        context.load_cert_chain(str(security.tls_certificate), str(security.tls_private_key))
        try:
            with context.wrap_socket(raw, server_hostname=host) as tls:
                tls.settimeout(0.5)
                with contextlib.suppress(TimeoutError):
                    tls.recv(1)  # a peer that rejects our certificate says so after the handshake (TLS 1.3)
        except ssl.SSLCertVerificationError as error:
            return (
                f"the peer's certificate is not one this node trusts ({error.verify_message}): "
                f"not signed by --bus.tls-root-ca, or not made for {host!r}"
            )
        except ssl.SSLError as error:
            reason = error.reason or str(error)
            if "UNKNOWN_CA" in reason or "BAD_CERTIFICATE" in reason or "CERTIFICATE_REQUIRED" in reason:
                return f"the peer refused this node's certificate ({reason}): not signed by the deployment's root CA"
            return f"the TLS handshake with {host}:{port} failed: {reason}"
        except OSError as error:
            return f"the TLS handshake with {host}:{port} failed: {error}"
    return (
        f"the TLS handshake with {host}:{port} works, but the peer gave no Zenoh session: it refused this "
        "node's user and password (--bus.user, --bus.password-file)"
    )

"""TLS for the HTTP clients, and the one rule about bearer tokens on the network.

- Which certificates a client trusts for `https://` addresses: the file of `--ca-cert` (a PEM
  bundle: a private CA, or a self-signed server certificate), else $SSL_CERT_FILE, else the system
  store. The servers take `--ssl-certfile/--ssl-keyfile` (teacher_server/serve.py).
- A bearer token is never sent in clear text across a network: a client holding a token refuses
  an `http://` address that is not loopback unless the user says the network is trusted
  (`--allow-insecure`). Loopback stays allowed: it never leaves the machine.

zenoh's TLS is configured in its own JSON5 file (`--zenoh-config`; deploy/zenoh/ has a worked
example), not here.
"""

from __future__ import annotations

import ipaddress
import os
import ssl
from collections.abc import Sequence
from urllib.parse import urlsplit

CA_ENV = "SSL_CERT_FILE"


class InsecureTransport(ValueError):
    """A bearer token would go over plain HTTP to another machine."""


def client_ssl_context(ca_cert: str | os.PathLike | None = None) -> ssl.SSLContext:
    """The context an HTTPS client verifies servers with: `ca_cert`, else $SSL_CERT_FILE, else the
    system store. ValueError naming the file when it cannot be read as PEM certificates."""
    cafile = ca_cert or os.environ.get(CA_ENV) or None
    try:
        return ssl.create_default_context(cafile=str(cafile)) if cafile else ssl.create_default_context()
    except (OSError, ssl.SSLError) as e:
        raise ValueError(f"CA certificate {cafile}: {getattr(e, 'strerror', None) or e}") from None


def is_loopback(host: str) -> bool:
    """127.0.0.0/8, ::1 and `localhost`: addresses that never leave the machine."""
    host = host.strip("[]").lower()
    if host == "localhost" or host.endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_token_transport(addresses: Sequence[str], token: str | None, allow_insecure: bool = False) -> None:
    """InsecureTransport if `token` would be sent over plain HTTP to a host that is not loopback."""
    if not token or allow_insecure:
        return
    for address in addresses:
        parts = urlsplit(address)
        if parts.scheme == "http" and not is_loopback(parts.hostname or ""):
            raise InsecureTransport(
                f"{address}: the bearer token would cross the network in clear text over plain HTTP; serve the teacher "
                "with --ssl-certfile/--ssl-keyfile and use https:// (--ca-cert for a private CA), or pass --allow-insecure "
                "if this network is trusted")

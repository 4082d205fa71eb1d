"""Teacher addresses, defined once: `http(s)://HOST:PORT`, `zenoh:ENDPOINT[@MODEL]`, `local:DIR`.

The client (protocol/client.py) takes the first two, comma-separated for several; `local:DIR` is
the trainer's teacher in its own process (teacher_server/local.py), which no client reaches.
"""

from __future__ import annotations

from collections.abc import Sequence

ZENOH_PREFIX = "zenoh:"  # zenoh:tcp/10.0.0.5:7447 (a router or a replica), zenoh:ENDPOINT@MODEL
LOCAL_PREFIX = "local:"  # local:DIR, the teacher's model folder loaded into the caller's process


def client_addresses(endpoints: str | Sequence[str]) -> list[str]:
    """The client's addresses from a comma-separated string or a list of them; ValueError says what is wrong."""
    items = endpoints.split(",") if isinstance(endpoints, str) else [a for e in endpoints for a in e.split(",")]
    addrs = [a.strip().rstrip("/") for a in items if a.strip()]
    if not addrs:
        raise ValueError("no teacher address given")
    for a in addrs:
        if a.startswith(ZENOH_PREFIX):
            if "/" not in a[len(ZENOH_PREFIX):]:
                raise ValueError(f"teacher address {a!r}: zenoh:<endpoint> needs an endpoint such as zenoh:tcp/127.0.0.1:7447")
        elif not a.startswith(("http://", "https://")):
            raise ValueError(f"teacher address {a!r} must start with http://, https:// or zenoh: (e.g. zenoh:tcp/127.0.0.1:7447)")
    return addrs

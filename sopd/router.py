"""`sopd router`: a zenoh router in this process, for machines without `zenohd`.

Replicas (`sopd teacher serve --zenoh-connect ENDPOINT`) and clients (`--teacher zenoh:ENDPOINT`)
meet through it; the upstream `zenohd` (or the eclipse/zenoh image) does the same job with the
same keys. `--zenoh-config` (the flag `sopd teacher serve` has; `--config` is its old spelling)
passes a zenoh JSON5 file through (auth: `transport/auth/usrpwd`; TLS:
`tls/...` endpoints and `transport/link/tls`). No torch is imported.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from protocol.flags import DeprecatedAlias
from protocol.zenoh_transport import Router


def add_cli(groups) -> None:
    p = groups.add_parser("router", help="run a zenoh router in this process", description=__doc__,
                           epilog="exit codes:\n  0  stopped by SIGTERM or Ctrl-C\n  2  it could not listen (address in use, a wrong endpoint or config)",
                           formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--listen", action="append", required=True, metavar="ENDPOINT", help="e.g. tcp/0.0.0.0:7447 (repeatable)")
    p.add_argument("--zenoh-config", default=None, metavar="FILE", help="a zenoh JSON5 config, passed through")
    p.add_argument("--config", dest="zenoh_config", action=DeprecatedAlias, new="--zenoh-config", metavar="FILE")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        router = Router(args.listen, config_file=args.zenoh_config)
    except (ConnectionError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    with router:
        print(f"zenoh router listening on {', '.join(args.listen)}", flush=True)
        while not stop.wait(0.5):
            pass
    return 0

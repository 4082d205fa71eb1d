"""Flags every `sopd` command spells the same way, and old spellings that still work.

One name per concept across commands: the teacher's bearer token file is `--teacher-token-file`
wherever it is read (the replica and its clients alike, as the environment variable
`SOPD_TEACHER_TOKEN_FILE` is one for both); an output folder is `--out`; a zenoh JSON5 file is
`--zenoh-config`; `--config` is the trainer's YAML. An old spelling (`--token-file` on `serve`,
`--dir` on `demo` and `cluster up`, `--config` on `router`) is kept as a `DeprecatedAlias`: it
sets the same value and says once, on stderr, what to type instead. No torch is imported.
"""

from __future__ import annotations

import argparse
import sys

from protocol.auth import TOKEN_ENV, TOKEN_FILE_ENV


class DeprecatedAlias(argparse.Action):
    """An old spelling of the flag `new`: stores into the new flag's dest, warns once per process.

    Add it after the new flag, with the same dest: `default=SUPPRESS` keeps it from overwriting the
    new flag's default."""

    warned: set[str] = set()  # per process: a launcher that parses twice warns once

    def __init__(self, option_strings, dest, *, new: str, **kwargs):
        self.new = new
        kwargs.setdefault("default", argparse.SUPPRESS)
        kwargs.setdefault("help", f"deprecated spelling of {new}")
        super().__init__(option_strings, dest, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        if option_string not in DeprecatedAlias.warned:
            DeprecatedAlias.warned.add(option_string)
            print(f"warning: {option_string} is deprecated and will be removed; use {self.new} (same meaning)", file=sys.stderr)
        setattr(namespace, self.dest, values)


TOKEN_FILE_FLAG = "--teacher-token-file"
TOKEN_FILE_HELP = f"file holding the teacher's bearer token (HTTP); default ${TOKEN_FILE_ENV}, else the token in ${TOKEN_ENV}"


def add_token_file_flag(parser: argparse.ArgumentParser, help: str = TOKEN_FILE_HELP) -> None:
    """`--teacher-token-file FILE` (dest `teacher_token_file`): the trainer's config field of the same name makes its flag."""
    parser.add_argument(TOKEN_FILE_FLAG, dest="teacher_token_file", default=None, metavar="FILE", help=help)


def add_tls_server_flags(parser: argparse.ArgumentParser) -> None:
    """`--ssl-certfile/--ssl-keyfile` of every sopd server (teacher, student): HTTPS when both are given."""
    g = parser.add_argument_group("TLS", "serve HTTPS instead of HTTP (clients: https:// and --ca-cert)")
    g.add_argument("--ssl-certfile", default=None, metavar="PEM", help="the server's certificate (then its chain), PEM")
    g.add_argument("--ssl-keyfile", default=None, metavar="PEM", help="its private key, PEM")


CA_CERT_HELP = "PEM file of the CA (or self-signed certificate) that https:// teachers are verified with; default $SSL_CERT_FILE, else the system store"
ALLOW_INSECURE_HELP = "send the bearer token over plain http:// to a host that is not loopback (a trusted network only; prefer https://)"


def add_tls_client_flags(parser: argparse.ArgumentParser) -> None:
    """`--ca-cert FILE` and `--allow-insecure` of every teacher client command (dest `ca_cert`, `allow_insecure`)."""
    parser.add_argument("--ca-cert", default=None, metavar="PEM", help=CA_CERT_HELP)
    parser.add_argument("--allow-insecure", action="store_true", help=ALLOW_INSECURE_HELP)

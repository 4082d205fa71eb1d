"""The field's CLI conventions across every `sopd` command, read from the real parser tree:
`sopd --version`; exit codes in every command's --help; one flag name per concept (the token file, the output folder, the zenoh config,
the device default); old spellings still work, set the same value and say so once; `--log-level`
takes only real levels. Parser-level only: nothing is started."""

from __future__ import annotations

import argparse
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from protocol.flags import TOKEN_FILE_FLAG, DeprecatedAlias
from sopd import cli

REPO = Path(__file__).resolve().parents[1]


def leaves(monkeypatch) -> dict[str, argparse.ArgumentParser]:
    """Every leaf command's parser, by prog ("sopd teacher serve")."""
    monkeypatch.setattr(sys, "argv", ["sopd"])  # no command named: every subcommand registers

    def walk(parser):
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]  # argparse has no public walk
        if not subs:
            yield parser
        for action in subs:
            for child in action.choices.values():
                yield from walk(child)

    return {p.prog: p for p in walk(cli.build_parser())}


def options(parser: argparse.ArgumentParser, *, deprecated: bool = False) -> dict[str, argparse.Action]:
    """The parser's flags (each spelling) -> its action; the deprecated spellings only when asked."""
    return {o: a for a in parser._actions for o in a.option_strings if isinstance(a, DeprecatedAlias) == deprecated}


def parse(argv: list[str], monkeypatch) -> argparse.Namespace:
    monkeypatch.setattr(sys, "argv", ["sopd", *argv])  # heavy subcommands register when named
    return cli.build_parser().parse_args(argv)


def test_version_is_the_installed_distributions_and_imports_no_torch():
    code = ("import sys; from sopd.cli import main\ntry: main(['--version'])\nexcept SystemExit as e: rc = e.code\n"
            "assert 'torch' not in sys.modules, 'sopd --version imported torch'; sys.exit(rc)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert out.returncode == 0, out.stderr
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]
    assert out.stdout.strip() == f"sopd {pyproject}"


def test_every_sopd_command_lists_its_exit_codes(monkeypatch):
    """Every leaf command's --help ends with its exit codes."""
    found = leaves(monkeypatch)
    assert {"sopd student train", "sopd eval", "sopd teacher query", "sopd cluster up"} <= set(found)
    missing = [prog for prog, p in found.items() if "exit codes:" not in (p.epilog or "")]
    assert not missing, missing


def test_one_flag_name_per_concept_across_commands(monkeypatch):
    found = leaves(monkeypatch)
    assert {"sopd teacher serve", "sopd teacher query", "sopd student train", "sopd demo", "sopd cluster up", "sopd router"} <= set(found)
    for prog, parser in found.items():
        flags = options(parser)
        # the teacher's bearer token file: one spelling, on the replica and on every client
        token = [o for o, a in flags.items() if "token" in a.dest and "file" in a.dest]
        # (the student server's own token, for its robot clients, is another secret: its own name)
        assert token in ([], [TOKEN_FILE_FLAG]) or (prog, token) == ("sopd student serve", ["--student-token-file"]), (prog, token)
        # an output folder is --out, a zenoh JSON5 file --zenoh-config, --config is the trainer's YAML
        assert not {"--dir", "--output", "--output-dir", "--token-file"} & set(flags), prog
        if "--config" in flags:
            assert prog == "sopd student train", prog
        if "--device" in flags:
            assert flags["--device"].default in ("auto", None), (prog, flags["--device"].default)  # None: the trainer's config default
    from student_worker.config import TrainConfig

    assert TrainConfig.__dataclass_fields__["device"].default == "auto"
    for prog in ("sopd teacher serve", "sopd teacher query", "sopd teacher info", "sopd teacher label", "sopd student train"):
        assert TOKEN_FILE_FLAG in options(found[prog]), prog


@pytest.mark.parametrize("old,new", [
    (["teacher", "serve", "--model", "m", "--token-file", "t"], ["teacher", "serve", "--model", "m", "--teacher-token-file", "t"]),
    (["router", "--listen", "tcp/127.0.0.1:7447", "--config", "z.json5"], ["router", "--listen", "tcp/127.0.0.1:7447", "--zenoh-config", "z.json5"]),
    (["demo", "--dir", "runs/d"], ["demo", "--out", "runs/d"]),
    (["cluster", "up", "--dir", "runs/c"], ["cluster", "up", "--out", "runs/c"]),
], ids=["serve --token-file", "router --config", "demo --dir", "cluster --dir"])
def test_an_old_spelling_sets_the_same_value_and_warns_once(old, new, monkeypatch, capsys):
    monkeypatch.setattr(DeprecatedAlias, "warned", set())
    expected = vars(parse(new, monkeypatch))
    assert capsys.readouterr().err == ""
    assert vars(parse(old, monkeypatch)) == expected
    assert vars(parse(old, monkeypatch)) == expected  # a second parse in the same process: no second warning
    err = capsys.readouterr().err.strip().splitlines()
    old_flag, new_flag = next(o for o in old if o not in new), next(n for n in new if n not in old)
    assert len(err) == 1 and old_flag in err[0] and "deprecated" in err[0] and new_flag in err[0], err


def test_the_defaults_are_unchanged_by_the_aliases(monkeypatch):
    """An alias given nowhere does not overwrite its flag's default (argparse sets every action's default)."""
    assert parse(["cluster", "up"], monkeypatch).out == "runs/cluster"
    assert parse(["demo"], monkeypatch).out is None
    assert parse(["teacher", "serve", "--model", "m"], monkeypatch).teacher_token_file is None


def test_log_level_takes_only_real_levels(monkeypatch, capsys):
    assert parse(["teacher", "serve", "--model", "m", "--log-level", "DEBUG"], monkeypatch).log_level == "debug"
    with pytest.raises(SystemExit) as e:
        parse(["teacher", "serve", "--model", "m", "--log-level", "verbose"], monkeypatch)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--log-level" in err and "'verbose'" in err and "warning" in err, err

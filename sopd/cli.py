"""The `sopd` console script: one argparse tree; each component registers its own subcommand."""

from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sopd", description="Selective on-policy distillation with a remote teacher.",
                                     epilog="Each command's --help lists its exit codes. 2 is always a usage error (a wrong "
                                            "flag, file or request); `sopd student train` and `sopd teacher label` exit 3 only "
                                            "when the teacher is unreachable past their deadline.")
    parser.add_argument("--version", action="version", version=f"sopd {_version()}")
    groups = parser.add_subparsers(dest="group", required=True)

    models = groups.add_parser("models", help="model presets").add_subparsers(dest="cmd", required=True)
    teacher = groups.add_parser("teacher", help="run or query a teacher service").add_subparsers(dest="cmd", required=True)
    student = groups.add_parser("student", help="train a student against a teacher").add_subparsers(dest="cmd", required=True)
    data = groups.add_parser("data", help="convert or synthesise task data").add_subparsers(dest="cmd", required=True)

    # Imports stay inside: `sopd teacher query`, `teacher info` and `router` must not pay for torch.
    from sopd import cluster, info, query, router

    query.add_cli(teacher)
    info.add_cli(teacher)
    router.add_cli(groups)
    cluster.add_cli(groups)
    if _wants(("data",)):  # torch-free (task/)
        from task import convert, synth

        convert.add_cli(data)
        synth.add_cli(data)
    if _wants(("models",)):
        from models import tiny

        tiny.add_cli(models)
    if _wants(("teacher", "serve")):
        from teacher_server import serve

        serve.add_cli(teacher)
    if _wants(("teacher", "label")):  # reads records as the trainer does (student_worker), so torch
        from sopd import label

        label.add_cli(teacher)
    if _wants(("teacher", "score-store")):  # the trainer's records and reference ids, so torch
        from sopd import score_store

        score_store.add_cli(teacher)
    if _wants(("student",)):
        from student_worker import train

        train.add_cli(student)
    if _wants(("student", "serve")):  # the student as a policy over HTTP (composes both sides: sopd/)
        from sopd import student_serve

        student_serve.add_cli(student)
    if _wants(("eval",)):
        from student_worker import task_eval

        task_eval.add_cli(groups)
    if _wants(("demo",)):  # light to register: its stages import torch only when they run
        from sopd import demo

        demo.add_cli(groups)
    return parser


def _version() -> str:
    """The installed distribution's version (pyproject.toml); a source tree that was never installed says so."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("sopd")
    except PackageNotFoundError:
        return "unknown (not installed: pip install -e .)"


def _wants(prefix: tuple[str, ...]) -> bool:
    """Register heavy subcommands only when asked for (or for --help listings)."""
    argv = [a for a in sys.argv[1:] if not a.startswith("-")]
    if not argv and "--version" in sys.argv[1:]:  # prints and exits: registers nothing, imports no torch
        return False
    return not argv or tuple(argv[: len(prefix)]) == prefix or argv[:1] == [prefix[0]] and len(argv) == 1


def main(argv: list[str] | None = None) -> int:
    if argv is not None:
        sys.argv = [sys.argv[0], *argv]
    args = build_parser().parse_args()
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())

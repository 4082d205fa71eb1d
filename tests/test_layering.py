"""One-way layering: protocol <- models <- task <- teacher_server / student_worker <- sopd.

Read from the source with `ast` (every import, lazy ones inside functions included), so a new
import that points up or sideways fails here, not in a user's traceback.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYER = {"protocol": 0, "models": 1, "task": 2, "teacher_server": 3, "student_worker": 3, "sopd": 4}
# Sideways imports that are allowed, each for a reason:
# the trainer's `--teacher local:DIR` runs the teacher engine in its own process (lazy import).
SIDEWAYS = {("student_worker", "teacher_server.local")}
NO_TORCH = {"protocol", "task"}  # importable without torch (the query CLI, data conversion)


def _imports(path: Path) -> list[str]:
    names = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.append(node.module)
            names += [f"{node.module}.{a.name}" for a in node.names]
    return names


def _modules():
    for package in LAYER:
        for path in sorted((ROOT / package).rglob("*.py")):
            yield package, path


def test_every_layer_exists():
    assert all((ROOT / p / "__init__.py").is_file() for p in LAYER)


@pytest.mark.parametrize("package,path", list(_modules()), ids=lambda v: str(v.relative_to(ROOT)) if isinstance(v, Path) else v)
def test_imports_point_down(package, path):
    for name in _imports(path):
        top = name.split(".")[0]
        if top not in LAYER or top == package:
            continue
        allowed = LAYER[top] < LAYER[package] or any(
            package == p and (name == t or name.startswith(t + ".")) for p, t in SIDEWAYS)
        # `from teacher_server import local` appears as both "teacher_server" and "teacher_server.local"
        if not allowed and any(package == p and t.startswith(name + ".") for p, t in SIDEWAYS):
            allowed = True
        assert allowed, f"{path.relative_to(ROOT)} imports {name}: {package} (layer {LAYER[package]}) may not import {top} (layer {LAYER[top]})"
        if package in NO_TORCH:
            assert top not in ("torch", "transformers"), f"{path.relative_to(ROOT)} imports {name}"


def test_no_torch_in_the_lowest_layers():
    for package, path in _modules():
        if package in NO_TORCH:
            bad = [n for n in _imports(path) if n.split(".")[0] in ("torch", "transformers")]
            assert not bad, f"{path.relative_to(ROOT)} imports {bad}"


def test_no_import_cycle_between_modules():
    graph = {}
    for _, path in _modules():
        mod = ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
        graph[mod] = set()
        for name in _imports(path):
            parts = name.split(".")
            for i in range(len(parts), 0, -1):  # the longest prefix that is one of our modules
                cand = ".".join(parts[:i])
                if (ROOT / Path(*parts[:i])).with_suffix(".py").is_file():
                    graph[mod].add(cand)
                    break
    state: dict[str, int] = {}

    def visit(node, trail):
        state[node] = 1
        for nxt in graph.get(node, ()):
            if state.get(nxt) == 1:
                raise AssertionError("import cycle: " + " -> ".join(trail + [node, nxt]))
            if nxt not in state:
                visit(nxt, trail + [node])
        state[node] = 2

    for node in graph:
        if node not in state:
            visit(node, [])


# The loss package is tensors in, sums and counts out: nothing of rollouts, teachers, checkpoints,
# the protocol's client or the trainer, so a new method or selection rule is tested on tensors alone.
LOSS_MAY_NOT_IMPORT = ("student_worker.rollout", "student_worker.teacher", "student_worker.checkpoint",
                       "student_worker.train", "student_worker.heldout", "teacher_server", "protocol.client")


@pytest.mark.parametrize("path", sorted((ROOT / "student_worker" / "loss").rglob("*.py")), ids=lambda p: p.name)
def test_the_loss_package_imports_no_rollouts_teachers_or_checkpoints(path):
    for name in _imports(path):
        assert not any(name == m or name.startswith(m + ".") for m in LOSS_MAY_NOT_IMPORT), \
            f"{path.relative_to(ROOT)} imports {name}"


# ---- no module reaches another's private names ----------------------------------------------

# module path -> the private names of one workaround there. At most one, and torch-internal only:
# FSDP2 picks its root module at the first forward, but generation runs the vision blocks before
# any forward of the root, so student.py fixes the root at wrap time through
# `model._get_fsdp_state()._lazy_init()` (torch has no public call for it).
PRIVATE_ALLOWED: dict[str, set[str]] = {"student_worker/student.py": {"_get_fsdp_state", "_lazy_init"}}
# TEMPORARY: the teacher side (teacher_server/, protocol/) is being fixed in parallel (issue 17);
# the lead removes this list after merging it. module path -> private names reached. Empty when
# this test was written: nothing there reaches another's private names today.
PENDING_TEACHER_SIDE: dict[str, set[str]] = {}


def _private_reaches(path: Path) -> list[str]:
    """`x._name` with x not self/cls, and `from m import _name`; dunders are not private."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
            base = node.value
            if not (isinstance(base, ast.Name) and base.id in ("self", "cls")):
                found.append(node.attr)
        elif isinstance(node, ast.ImportFrom):
            found += [a.name for a in node.names if a.name.startswith("_") and not a.name.startswith("__")]
    return found


@pytest.mark.parametrize("package,path", list(_modules()), ids=lambda v: str(v.relative_to(ROOT)) if isinstance(v, Path) else v)
def test_no_module_reaches_a_private_name_of_another(package, path):
    where = str(path.relative_to(ROOT))
    allowed = PRIVATE_ALLOWED.get(where, set()) | PENDING_TEACHER_SIDE.get(where, set())
    bad = [n for n in _private_reaches(path) if n not in allowed]
    assert not bad, f"{where} reaches private names of other objects or modules: {sorted(set(bad))}"


def test_the_allow_lists_hold_only_what_is_still_there():
    assert len(PRIVATE_ALLOWED) <= 1
    assert all(where.startswith(("teacher_server/", "protocol/")) for where in PENDING_TEACHER_SIDE)
    for where, names in [*PRIVATE_ALLOWED.items(), *PENDING_TEACHER_SIDE.items()]:
        for name in names:
            assert name in _private_reaches(ROOT / where), f"{where} no longer reaches {name}: remove it from the list"

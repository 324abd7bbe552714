"""The folder tree is the architecture: every import (module level or inside a function) points down a room, or
stays in its own room. The rooms, lowest first; a module may import only from rooms before its own."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: (room, its folder or file). scarlib.tasks and scarlib.algorithms install from tasks/ and algorithms/.
ROOMS = [
    ("scarlib.stopping", "scarlib/stopping.py"),
    ("scarlib.fields", "scarlib/fields.py"),
    ("scarlib.aggregate", "scarlib/aggregate"),
    ("scarlib.envs", "scarlib/envs"),
    ("scarlib.tasks", "tasks"),
    ("scarlib.algorithms", "algorithms"),
    ("scarlib.logging", "scarlib/logging"),
    ("scarlib.config", "scarlib/config"),
    ("scarlib.report", "scarlib/report"),
    ("scarlib.runs", "scarlib/runs"),
    ("scarlib.evaluate", "scarlib/evaluate"),
    ("scarlib.train", "scarlib/train"),
    ("scarlib.process", "scarlib/process.py"),
    ("scarlib.commands", "scarlib/commands"),
    ("scarlib.cli", "scarlib/cli.py"),
    ("scarlib", "scarlib/__init__.py"),
]
RANK = {name: i for i, (name, _) in enumerate(ROOMS)}


def room_of(module: str) -> str:
    """The room a dotted module name belongs to (the longest room name it starts with)."""
    best = max((r for r in RANK if module == r or module.startswith(r + ".")), key=len)
    return best


def imports(path: Path) -> list[tuple[int, str]]:
    """Every ``scarlib`` module ``path`` imports, with its line (``from scarlib import x`` counts as the package)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names if a.name.split(".")[0] == "scarlib"]
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "scarlib":
            found.append((node.lineno, node.module))
    return found


def test_room_of_by_hand():
    assert room_of("scarlib.train.trainer") == "scarlib.train"
    assert room_of("scarlib.stopping") == "scarlib.stopping"
    assert room_of("scarlib") == "scarlib"


def test_every_module_is_in_a_room():
    covered = set()
    for _, where in ROOMS:
        p = ROOT / where
        covered |= {p} if p.is_file() else set(p.rglob("*.py"))
    modules = {*ROOT.glob("scarlib/**/*.py"), *ROOT.glob("tasks/*.py"), *ROOT.glob("algorithms/*.py")}
    assert modules - covered == set(), sorted(str(m.relative_to(ROOT)) for m in modules - covered)


def test_imports_point_down():
    upward = []
    for room, where in ROOMS:
        p = ROOT / where
        for path in [p] if p.is_file() else sorted(p.rglob("*.py")):
            for line, target in imports(path):
                to = room_of(target)
                if RANK[to] > RANK[room]:
                    upward.append(f"{path.relative_to(ROOT)}:{line} ({room}) imports {target} ({to})")
    assert upward == [], "\n".join(upward)

"""The import graph points one way (docs: ARCHITECTURE.md, "Directions").

Every ``import activegeo.X`` in ``src/activegeo`` (module level or inside a function) is
read with ``ast``; a module may import its own floor or a lower one, never a higher one.
``python -m pytest tests/test_layers.py -q`` checks it; ``python tests/test_layers.py``
prints the graph between floors.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "activegeo"

# floor of each top-level part of the package, lowest first; train and eval share a floor
# (trainers select checkpoints by the evaluator's closed loop; eval never opens a trainer)
FLOORS = {
    "utils": 0, "geometry": 1, "synth": 2, "data": 3, "models": 4, "policy": 5, "rollout": 6,
    "eval": 7, "train": 7, "env": 8, "agent": 8, "report": 9, "pipeline": 10, "seeds": 11, "reproduce": 12,
    "cli": 13,
}
# pairs on one floor that still may not meet
FORBIDDEN = {("eval", "train")}


def part_of(path: Path) -> str:
    rel = path.relative_to(SRC)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def imports(path: Path) -> list[tuple[int, str]]:
    """(line, top-level part) of every ``activegeo.*`` import in ``path``."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        for name in names:
            parts = name.split(".")
            if parts[0] == "activegeo" and len(parts) > 1:
                out.append((node.lineno, parts[1]))
    return out


def upward_imports() -> list[str]:
    bad = []
    for path in sorted(SRC.rglob("*.py")):
        if path.name == "__init__.py" and path.parent == SRC:
            continue
        me = part_of(path)
        for line, other in imports(path):
            if other == me or other not in FLOORS:
                continue
            if FLOORS[other] > FLOORS[me] or (me, other) in FORBIDDEN:
                bad.append(f"{path.relative_to(SRC.parent)}:{line}: {me} imports {other}")
    return bad


def test_every_part_has_a_floor():
    parts = {part_of(p) for p in SRC.rglob("*.py") if p != SRC / "__init__.py"}
    assert parts <= set(FLOORS), sorted(parts - set(FLOORS))


def test_no_import_points_upward():
    assert upward_imports() == []


def test_lower_floors_never_import_train():
    lower = ("eval", "env", "rollout", "policy", "models", "data", "agent", "geometry", "synth", "utils")
    found = [p for p in upward_imports() if p.split(": ")[1].startswith(lower)]
    assert found == []
    for path in SRC.rglob("*.py"):
        if part_of(path) in lower:
            assert all(other != "train" for _, other in imports(path)), path


if __name__ == "__main__":
    edges: dict[tuple[str, str], int] = {}
    for path in SRC.rglob("*.py"):
        for _, other in imports(path):
            me = part_of(path)
            if other != me and other in FLOORS:
                edges[(me, other)] = edges.get((me, other), 0) + 1
    for (a, b), n in sorted(edges.items(), key=lambda e: (-FLOORS[e[0][0]], e[0])):
        print(f"{a:>9} (floor {FLOORS[a]:2d}) -> {b:<9} (floor {FLOORS[b]:2d})  {n} import(s)")
    bad = upward_imports()
    print("\n".join(bad) if bad else "no upward import")
    sys.exit(1 if bad else 0)

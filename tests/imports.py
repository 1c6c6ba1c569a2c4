"""What the house-rule tests read: the top-level packages each module of a folder imports."""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def imported_roots(folder: str) -> Iterator[tuple[Path, set[str]]]:
    """Each ``.py`` file of ``folder`` (relative to the repository) with the top-level package
    names it imports (``import a.b`` and ``from a.b import c`` give ``a``)."""
    for path in sorted((ROOT / folder).glob("*.py")):
        roots: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                roots.update(a.name.split(".")[0] for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                roots.add((node.module or "").split(".")[0])
        yield path, roots

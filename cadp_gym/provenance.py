"""Where a result came from: the package version and the git commit of the code that made it."""

from __future__ import annotations

import subprocess
from pathlib import Path
from typing import Any

__all__ = ["code_version", "short_commit"]


def code_version() -> dict[str, Any]:
    """The package version and, in a git checkout, the commit and whether the tree is dirty:
    ``{"cadp_gym": "0.1.0", "git": "<sha>" | "unknown", "dirty": bool | None}``."""
    from cadp_gym import __version__

    out: dict[str, Any] = {"cadp_gym": __version__, "git": "unknown", "dirty": None}
    here = Path(__file__).resolve().parent
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10)
        if sha.returncode == 0:
            out["git"] = sha.stdout.strip()
            st = subprocess.run(["git", "status", "--porcelain"], cwd=here, capture_output=True, text=True, timeout=10)
            out["dirty"] = bool(st.stdout.strip())
    except (OSError, subprocess.SubprocessError):
        pass
    return out


def short_commit(dirty: str = "+dirty") -> str:
    """:func:`code_version`'s commit as a short hash, followed by ``dirty`` when the tree has
    uncommitted changes (``"unknown"`` outside a git checkout)."""
    v = code_version()
    return f"{str(v.get('git') or 'unknown')[:7]}{dirty if v.get('dirty') else ''}"

"""Where a benchmark's results go: ``OUT/results.json`` (the records) and ``OUT/results.md`` (the
table that ``docs/results.md`` quotes)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

__all__ = ["write_report"]


def write_report(out: Path, results: Any | None, markdown: str) -> None:
    """Create ``out`` and write ``results.json`` (unless ``results`` is None; values JSON cannot
    hold are written as their ``str``) and ``results.md``."""
    out.mkdir(parents=True, exist_ok=True)
    if results is not None:
        (out / "results.json").write_text(json.dumps(results, indent=1, default=str))
    (out / "results.md").write_text(markdown)

"""Where a benchmark's results go: ``OUT/results.json`` (the records), ``OUT/results.md`` (the
table that ``docs/results.md`` quotes) and ``OUT/provenance.json`` (the command line, and the
commit of the code as the process started: a long run keeps the code it imported, whatever is
committed while it runs)."""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from cadp_gym.provenance import code_version

_STARTED = {"code": code_version(), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}

__all__ = ["update_section", "write_report"]


def write_report(out: Path, results: Any | None, markdown: str, argv: Sequence[str] | None = None) -> None:
    """Create ``out`` and write ``results.json`` (unless ``results`` is None; values JSON cannot
    hold are written as their ``str``), ``results.md`` and ``provenance.json`` (``argv``: the
    benchmark's arguments, default this process's command line)."""
    out.mkdir(parents=True, exist_ok=True)
    if results is not None:
        (out / "results.json").write_text(json.dumps(results, indent=1, default=str))
    (out / "results.md").write_text(markdown)
    args = list(sys.argv if argv is None else [sys.argv[0], *argv])
    record = {**_STARTED, "argv": args, "written": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    (out / "provenance.json").write_text(json.dumps(record, indent=1))


def update_section(doc: Path, text: str, name: str) -> None:
    """Write ``text`` into the Markdown file ``doc`` between the markers
    ``<!-- NAME:begin -->`` and ``<!-- NAME:end -->``, replacing what was there (the rest of the
    file untouched); without the markers, the block is appended (a missing file is created)."""
    begin, end = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
    body = doc.read_text() if doc.exists() else ""
    block = f"{begin}\n{text}\n{end}"
    if begin in body and end in body:
        head, rest = body.split(begin, 1)
        body = head + block + rest.split(end, 1)[1]
    else:
        body = body.rstrip("\n") + "\n\n" + block + "\n"
    doc.write_text(body)

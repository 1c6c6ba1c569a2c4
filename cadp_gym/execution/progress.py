"""The driver's progress bar over a batch of episodes: episodes done, ETA, violations so far."""

from __future__ import annotations

import sys
from collections.abc import Iterable, Mapping
from typing import Any

from tqdm import tqdm

__all__ = ["EpisodeBar"]


class EpisodeBar:
    """A tqdm bar counting episodes (its rate and ETA are tqdm's) with the episodes that violated a
    constraint so far (a record's ``any_violation``) in its postfix.

    Args:
        total: episodes of the whole run (those already recorded included).
        initial: episodes already recorded (a resumed run); their violations are ``violations``.
        violations: episodes with a violation among the ``initial`` ones.
        desc: the bar's label.
        disable: no bar (tests, ``--no-progress``).
    """

    def __init__(
        self, total: int, initial: int = 0, violations: int = 0, desc: str = "episodes", disable: bool = False
    ) -> None:
        self.violations = violations
        self._bar = tqdm(total=total, initial=initial, desc=desc, unit="ep", file=sys.stderr, disable=disable)
        self._show()

    def _show(self, note: str | None = None) -> None:
        text = f"violations {self.violations}"
        self._bar.set_postfix_str(text if note is None else f"{note}, {text}", refresh=False)

    def add(self, records: Iterable[Mapping[str, Any]], note: str | None = None) -> None:
        """Count finished episodes' records; ``note`` (e.g. the row) is shown beside the counts."""
        recs = list(records)
        self.violations += sum(bool(r.get("any_violation", False)) for r in recs)
        self._show(note)
        self._bar.update(len(recs))

    def close(self) -> None:
        self._bar.close()

    def __enter__(self) -> EpisodeBar:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

"""benchmarks.stall_causes (the causes of an unsuccessful wrapped episode) and benchmarks.wrapper_cost."""

from __future__ import annotations

from pathlib import Path

from benchmarks.stall_causes import CAUSES, classify, main

HELD = [True] * 10


def test_each_ending_gets_its_cause() -> None:
    assert classify(True, 0.0, 0.03, HELD, [None] * 10, 0.0, 0) == "success"
    assert classify(False, 0.02, 0.03, HELD, [None] * 10, 0.0, 1) == "at the goal, not at rest"
    fb = [None] * 9 + ["unsafe action, projection failed (solved)"]
    assert classify(False, 0.2, 0.03, HELD, fb, 0.01, 1) == "stopped short: committed stop kept"
    assert classify(False, 0.2, 0.03, HELD, [None] * 10, 0.01, 1) == "stopped short: deadlock at one obstacle"
    assert classify(False, 0.2, 0.03, HELD, [None] * 10, 0.01, 3) == "stopped short: deadlock in a pocket of several"
    assert classify(False, 0.2, 0.03, HELD, [None] * 10, 0.01, 0) == "stopped short: deadlock at no obstacle"
    # moving (2 cm or more over the window), or one decision executed as asked: not held
    assert classify(False, 0.2, 0.03, HELD, [None] * 10, 0.05, 1) == "timed out while moving"
    assert classify(False, 0.2, 0.03, [False, *HELD[1:]], [None] * 10, 0.0, 1) == "timed out while moving"


def test_a_short_run_writes_one_row_per_mode(tmp_path: Path) -> None:
    out = tmp_path / "sc"
    assert main(["--env", "CADP-Cluttered-v0", "--agents", "greedy", "--episodes", "2", "--out", str(out)]) == 0
    md = (out / "results.md").read_text()
    assert "| CADP-Cluttered-v0 | greedy | hold | 2 |" in md and "| CADP-Cluttered-v0 | greedy | detour | 2 |" in md
    assert all(c.replace("stopped short: ", "short: ") in md for c in CAUSES)


def test_the_wrapper_cost_is_measured_for_both_modes(tmp_path: Path) -> None:
    from benchmarks.wrapper_cost import main as cost_main

    assert cost_main(["--env", "CADP-Cluttered-v0", "--episodes", "1", "--no-progress", "--out", str(tmp_path)]) == 0
    res = __import__("json").loads((tmp_path / "results.json").read_text())["CADP-Cluttered-v0"]
    assert res["hold"]["decisions"] > 0 and res["detour"]["decisions"] > 0
    assert res["hold"]["median_ms"] <= res["hold"]["p99_ms"] <= res["hold"]["max_ms"]

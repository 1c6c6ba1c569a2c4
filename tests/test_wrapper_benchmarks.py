"""benchmarks.stall_causes (why a wrapped episode fails), benchmarks.wrapper_cost, benchmarks.wrapper_losses."""

from __future__ import annotations

import json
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


def test_the_wrapper_cost_is_measured_for_every_setting(tmp_path: Path) -> None:
    from benchmarks.wrapper_cost import main as cost_main

    assert cost_main(["--env", "CADP-Cluttered-v0", "--episodes", "1", "--no-progress", "--out", str(tmp_path)]) == 0
    res = json.loads((tmp_path / "results.json").read_text())["CADP-Cluttered-v0"]
    assert all(res[m]["decisions"] > 0 for m in ("hold", "local detours", "detour, RRT-Connect", "detour"))
    assert res["hold"]["median_ms"] <= res["hold"]["p99_ms"] <= res["hold"]["max_ms"]
    assert set(res["median_ratio"]) == {"local detours", "detour, RRT-Connect", "detour"}
    assert "local detours: median" in (tmp_path / "results.md").read_text()
    args = ["--env", "CADP-Cluttered-v0", "--episodes", "1", "--agent", "cadp", "--no-progress", "--out", str(tmp_path)]
    assert cost_main(args) == 0
    res = json.loads((tmp_path / "results.json").read_text())["CADP-Cluttered-v0"]
    assert res["first waypoint"]["decisions"] > 0 and res["agent plans"]["decisions"] > 0
    assert "agent plans: median" in (tmp_path / "results.md").read_text()


def test_the_wrapper_losses_pair_the_seeds_and_sort_the_losses(tmp_path: Path) -> None:
    from benchmarks.wrapper_losses import KINDS, compare, kind_of_loss, main

    def rec(mode: str, seed: int, success: bool, **kw: object) -> dict[str, object]:
        base = {"env": "E", "mode": mode, "seed": seed, "success": success, "any_violation": False,
                "stopped_short": False, "ended": "truncated", "truncation_reason": None,
                "interventions": 0}  # fmt: skip
        return {**base, **kw}

    records = [
        rec("nominal", 0, True), rec("wrapped", 0, False),  # timed out, never intervened
        rec("nominal", 1, True), rec("wrapped", 1, False, interventions=3),
        rec("nominal", 2, True), rec("wrapped", 2, False, stopped_short=True, interventions=10),
        rec("nominal", 3, False, any_violation=True), rec("wrapped", 3, True),
        rec("nominal", 4, True), rec("wrapped", 4, True),
        rec("nominal", 5, True),  # no wrapped partner: not paired
    ]  # fmt: skip
    assert kind_of_loss(records[1]) == KINDS[0] and kind_of_loss(records[3]) == KINDS[1]
    assert kind_of_loss(records[5]) == KINDS[2]
    (row,) = compare(records)
    assert row["paired"] == 5 and row["nominal"] == 4 and row["wrapped"] == 2
    assert row["lost_wrapped_only"] == 3 and row["lost_seeds"] == [0, 1, 2]
    assert row["kinds"] == {KINDS[0]: 1, KINDS[1]: 1, KINDS[2]: 1, KINDS[3]: 0}
    assert row["won_wrapped_only"] == 1 and row["nominal_losses_violating"] == 1
    (tmp_path / "episodes.jsonl").write_text("\n".join(json.dumps(r) for r in records))
    assert main([str(tmp_path)]) == 0
    assert "| E | 5 | 4 | 2 | 3 |" in (tmp_path / "wrapper_losses.md").read_text()

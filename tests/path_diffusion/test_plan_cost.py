"""benchmarks.plan_cost: one reset plan timed stage by stage, and its table."""

from __future__ import annotations

import json

from benchmarks.plan_cost import main, measure, table


def test_a_plan_is_timed_stage_by_stage_and_tabled(tmp_path, capsys) -> None:
    rows = measure("cadp", "CADP-Cluttered-v0", [1000])
    (r,) = rows
    stages = [k for k in ("sample", "screen", "project_paths", "retime_verify", "project") if k in r]
    assert {"sample", "screen", "retime_verify"} <= set(stages)
    assert abs(r["stages"] - sum(r[k] for k in stages)) < 1e-9
    assert 0 < r["stages"] <= r["reset"]  # the reset adds the goal IK to the plan's stages
    assert r["sampled"] >= 16 and 0 <= r["valid"] <= r["sampled"]
    text = table({"CADP-Cluttered-v0": rows})
    assert text.splitlines()[2].startswith("| Cluttered | 1 | ")
    assert main(["--scenarios", "CADP-NovelObstacle-v0", "--seeds", "1", "--json", str(tmp_path / "c.json"),
                 "--no-progress"]) == 0  # fmt: skip
    saved = json.loads((tmp_path / "c.json").read_text())
    assert list(saved["rows"]) == ["CADP-NovelObstacle-v0"] and "| NovelObstacle | 1 |" in capsys.readouterr().out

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


def test_replans_are_timed_from_a_wrapped_episode(capsys) -> None:
    rows = measure("cadp", "CADP-DynamicObstacle-v0", [1000], replans=True, warm_steps=3)
    assert rows, "the dynamic scenario's moving obstacles make the agent re-plan"
    assert all(r["reason"] != "reset" and r["warm"] for r in rows)  # after a candidate plan, warm-started
    assert all(r["cpu"] > 0 and r["sample"] > 0 for r in rows)
    text = table({"CADP-DynamicObstacle-v0": rows}, replans=True)
    assert "reset" not in text.splitlines()[0] and "| cpu |" in text.splitlines()[0]

"""The paper harness: every registered method runs, the records resume, the tables compute their cells."""

from __future__ import annotations

import json

import pytest

from benchmarks.methods import METHODS, missing_weights
from benchmarks.paper import interleave, main, plan_jobs
from benchmarks.paper.figures import efficiency, pareto_front
from benchmarks.paper.records import RecordStore, rerun_label, run_episodes
from benchmarks.paper.tables import Rate, row_stats, table_markdown
from cadp_gym.evaluation import CONSTRAINTS
from cadp_gym.registration import ENV_IDS

_OUTCOME = ("seed", "steps", "success", "violations", "collisions", "any_violation", "ended")


@pytest.mark.parametrize("method", list(METHODS))
def test_every_method_runs_two_short_episodes_in_each_scenario(method: str) -> None:
    # the learned rows whose weights are not kept yet run on the CADP weights: their pipeline is tested
    weights = "cadp" if missing_weights(METHODS[method]) else None
    for env_id in ENV_IDS:
        recs = run_episodes(method, env_id, [0, 1], max_steps=2, weights=weights)
        assert [r["seed"] for r in recs] == [0, 1]
        for r in recs:
            assert r["method"] == method and r["env"] == env_id and r["steps"] == 2
            assert set(r["violations"]) == set(CONSTRAINTS)
            assert r["agent_ms"] > 0 and r["wrapper_verify_ms"] >= 0
            if METHODS[method].agent in ("path", "baseline"):
                assert r["plans"] >= 1 and r["sample_ms"] > 0 and len(r["plan_ms"]) == r["plans"]
            if METHODS[method].executor == "qp":
                assert r["qp_ticks"] > 0 and 0 <= r["qp_infeasible"] <= r["qp_ticks"]
            if METHODS[method].executor == "wrapped":
                assert r["control_ms"] > 0


def _rec(method: str, seed: int, success: bool, violation: bool, env: str = "CADP-Cluttered-v0", **kw) -> dict:
    v = dict.fromkeys(CONSTRAINTS, 0)
    if violation:
        v["collision"] = 3
    return {
        "method": method, "env": env, "seed": seed, "steps": 10, "success": success,
        "time_to_goal_s": 4.0 + seed if success else None, "violations": v, "collisions": 3 * violation,
        "any_violation": violation, "tracking_error_cm": 1.0 + seed, "agent_ms": 100.0, "plans": 2,
        "sample_ms": 30.0, "plan_verify_ms": 20.0, "plan_ms": [25.0, 25.0], "wrapper_verify_ms": 10.0,
        "control_ms": 5.0, "qp_ticks": None, "qp_infeasible": None, **kw,
    }  # fmt: skip


def test_the_tables_compute_their_cells_from_fixed_records() -> None:
    recs = [_rec("cadp", s, success=s < 8, violation=False) for s in range(10)]
    s = row_stats(recs)
    assert (s["success"].k, s["success"].n) == (8, 10) and s["safety"].k == 10
    assert s["time_s"] == pytest.approx(7.5)  # the median of 4..11 s
    assert s["tracking_cm"] == pytest.approx(5.5)
    # per decision: (100 agent + 10 wrapper + 5 control) ms over 10 decisions; sampling 3, verification 3
    assert s["ms"]["total"] == pytest.approx(11.5) and s["ms"]["sampling"] == pytest.approx(3.0)
    assert s["ms"]["verification"] == pytest.approx(3.0) and s["ms"]["control"] == pytest.approx(0.5)
    assert s["plan_ms_median"] == 25.0
    qp = [
        _rec("clf_cbf_qp", k, success=k < 5, violation=False, qp_ticks=100, qp_infeasible=int(k % 2)) for k in range(10)
    ]
    q = row_stats(qp)
    assert (q["infeasible"].k, q["infeasible"].n) == (5, 10) and q["infeasible_ticks"] == pytest.approx(0.005)
    half = row_stats([_rec("cadp_no_smc", k, success=k < 4, violation=k < 2) for k in range(10)])
    md = table_markdown("III", {"cadp": s, "cadp_no_smc": half}, ["cadp", "cadp_no_smc"])
    lo, hi = Rate(8, 10).percent(), Rate(4, 10).percent()
    assert f"| Full CADP (`cadp`) | {lo} (96.4) |" in md
    assert f"| w/o Unified SMC (`cadp_no_smc`) | {hi} (68.7) | {Rate(8, 10).percent()} (85.2) | -50.0 (-29) |" in md
    assert "80.0 [49.0-94.3]" == lo  # Wilson 95 % for 8 of 10
    t2 = table_markdown("V", {"clf_cbf_qp": q}, ["clf_cbf_qp"], missing={"codig": "x"})
    assert f"| CLF-CBF-QP (`clf_cbf_qp`) | {Rate(5, 10).percent()} (55.0) | {Rate(5, 10).percent()} (45.0) |" in t2


def test_pareto_front_and_efficiency() -> None:
    pts = [(90.0, 100.0), (95.0, 80.0), (80.0, 90.0), (96.0, 70.0), (50.0, 100.0)]
    assert pareto_front(pts) == [0, 1, 3]
    assert efficiency(48.0) == pytest.approx(52.0) and efficiency(642.0) == 0.0


def test_the_store_resumes_after_a_torn_line_and_keeps_each_record_once(tmp_path) -> None:
    path = tmp_path / "records.jsonl"
    a, b, c = (_rec("cadp", s, True, False) for s in range(3))
    store = RecordStore(path)
    assert store.add([a, b]) == 2
    path.write_text(path.read_text() + json.dumps(c)[:40])  # a killed run's half-written line
    again = RecordStore(path)
    assert len(again) == 2 and ("cadp", "CADP-Cluttered-v0", 2) not in again
    assert again.add([b, c]) == 1
    assert [r["seed"] for r in RecordStore(path)] == [0, 1, 2]
    assert len(path.read_text().splitlines()) == 4  # two records, the torn line, the third record


def test_a_rerun_record_supersedes_the_old_one_in_any_merge_order(tmp_path) -> None:
    old, other = _rec("cadp", 0, False, True), _rec("cadp", 1, True, False)
    new = {**_rec("cadp", 0, True, False), "rerun": "2026-12-17"}
    store = RecordStore(tmp_path / "a.jsonl")
    assert store.add([old, other]) == 2 and store.add([new]) == 1 and store.add([old]) == 0
    assert store.get(("cadp", "CADP-Cluttered-v0", 0))["success"] is True
    assert len((tmp_path / "a.jsonl").read_text().splitlines()) == 3  # the superseded line kept
    assert RecordStore(tmp_path / "a.jsonl").get(("cadp", "CADP-Cluttered-v0", 0))["rerun"] == "2026-12-17"
    merged = RecordStore(tmp_path / "b.jsonl")  # the labelled record first, the old one after it
    assert merged.add([new]) == 1 and merged.add([old, other]) == 1
    assert [r["success"] for r in merged] == [True, True]


def test_rerun_runs_recorded_episodes_again_once(tmp_path) -> None:
    args = ["--tables", "II", "--methods", "ppo", "--episodes", "4", "--max-steps", "2", "--figures",
            "--out", str(tmp_path)]  # fmt: skip
    main(args)
    path = tmp_path / "records.jsonl"
    assert len(path.read_text().splitlines()) == 4
    main([*args, "--rerun", "r1"])
    assert len(path.read_text().splitlines()) == 8
    main([*args, "--rerun", "r1"])  # resumed: nothing left to run again
    main(args)  # and a plain run keeps the labelled records
    lines = path.read_text().splitlines()
    assert len(lines) == 8 and all(json.loads(x).get("rerun") == "r1" for x in lines[4:])
    assert sorted(rerun_label(r) for r in RecordStore(path)) == ["r1"] * 4
    with pytest.raises(SystemExit):
        main([*args, "--rerun", " "])


def test_records_come_in_from_a_compressed_file_and_are_not_run_again(tmp_path) -> None:
    import gzip

    recs = [_rec("ppo", s, True, False, env=e) for e in ENV_IDS for s in range(2)]
    src = tmp_path / "kept.jsonl.gz"
    src.write_bytes(gzip.compress("".join(json.dumps(r) + "\n" for r in recs).encode()))
    main(["--tables", "II", "--methods", "ppo", "--episodes", "8", "--figures", "--from-records", str(src),
          "--out", str(tmp_path / "o")])  # fmt: skip
    table = (tmp_path / "o" / "tables.md").read_text()
    assert "| PPO (`ppo`) | 100.0 [67.6-100.0] |" in table  # the 8 kept records, none run
    assert len(RecordStore(tmp_path / "o" / "records.jsonl")) == 8
    main(
        [
            "--tables",
            "II",
            "--methods",
            "ppo",
            "--episodes",
            "16",
            "--figures",
            "--no-run",
            "--out",
            str(tmp_path / "o"),
        ]
    )
    assert len(RecordStore(tmp_path / "o" / "records.jsonl")) == 8  # --no-run: the table from what there is


def test_an_interrupted_run_resumes_to_the_records_of_an_uninterrupted_one(tmp_path) -> None:
    args = ["--tables", "II", "--methods", "ppo", "expert", "--episodes", "8", "--max-steps", "3", "--figures"]
    main([*args, "--out", str(tmp_path / "full")])
    full = RecordStore(tmp_path / "full" / "records.jsonl")
    assert len(full) == 16
    lines = (tmp_path / "full" / "records.jsonl").read_text().splitlines()
    (tmp_path / "cut").mkdir()
    (tmp_path / "cut" / "records.jsonl").write_text("\n".join(lines[:5]) + "\n" + lines[5][:30])
    main([*args, "--out", str(tmp_path / "cut")])
    cut = RecordStore(tmp_path / "cut" / "records.jsonl")
    key = lambda r: (r["method"], r["env"], r["seed"])  # noqa: E731
    assert sorted(map(key, cut)) == sorted(map(key, full))
    for r in cut:
        twin = next(x for x in full if key(x) == key(r))
        assert {k: r[k] for k in _OUTCOME} == {k: twin[k] for k in _OUTCOME}
    table = (tmp_path / "cut" / "tables.md").read_text()
    assert "| PPO (`ppo`) |" in table and "8 episodes a row" in table


def test_a_method_without_its_weights_is_listed_as_not_run(tmp_path, monkeypatch) -> None:
    import benchmarks.paper as paper

    monkeypatch.setattr(paper, "missing_weights", lambda m: "not trained" if m.name == "vanilla" else None)
    main(["--tables", "II", "--methods", "vanilla", "--episodes", "4", "--max-steps", "1", "--out", str(tmp_path)])
    table = (tmp_path / "tables.md").read_text()
    assert "Not run: not trained." in table and "(`vanilla`) |" not in table
    assert not (tmp_path / "fig6.png").exists() and len(RecordStore(tmp_path / "records.jsonl")) == 0


def test_the_jobs_of_the_tables_overlap_in_their_seeds() -> None:
    need = plan_jobs(["II", "IV"], ["cadp"], list(ENV_IDS), None)
    assert need["cadp"]["CADP-Cluttered-v0"] == set(range(125))  # IV's 100 are among II's 125
    assert need["cadp"]["CADP-NarrowPassage-v0"] == set(range(125))
    quick = plan_jobs(["II", "V"], ["cadp", "clf_cbf_qp"], list(ENV_IDS), None, quick=True)
    assert quick["cadp"] == {e: {0} for e in ENV_IDS}


def test_the_rows_chunks_are_taken_in_turn_each_once() -> None:
    groups = [[("a", k) for k in range(3)], [("b", 0)], [], [("c", k) for k in range(2)]]
    order = interleave(groups)
    assert order == [("a", 0), ("b", 0), ("c", 0), ("a", 1), ("c", 1), ("a", 2)]
    assert sorted(order) == sorted(x for g in groups for x in g)
    assert interleave([]) == []


def test_the_docs_are_written_only_from_records_of_committed_code(tmp_path) -> None:
    """Each table names the commits its rows' records came from; --update-docs refuses records of
    uncommitted or unknown code unless --allow-dirty, and then the header counts them."""
    import gzip

    from benchmarks.paper.tables import commits_of, committed

    recs = [_rec("ppo", s, True, False, env=e, code="abc1234") for e in ENV_IDS for s in range(2)]
    recs[0]["code"], recs[1]["code"] = "def5678+dirty", None
    assert commits_of(recs) == {"abc1234": 6, "def5678+dirty": 1, "unknown": 1}
    assert committed("abc1234") and not committed("def5678+dirty") and not committed("unknown")
    src = tmp_path / "kept.jsonl.gz"
    src.write_bytes(gzip.compress("".join(json.dumps(r) + "\n" for r in recs).encode()))
    doc = tmp_path / "results.md"
    doc.write_text("# Results\n")
    args = ["--tables", "II", "--methods", "ppo", "--episodes", "8", "--figures", "--no-run",
            "--from-records", str(src), "--out", str(tmp_path / "o"), "--update-docs", str(doc)]  # fmt: skip
    assert main(args) == 2 and doc.read_text() == "# Results\n"  # refused, the doc untouched
    table = (tmp_path / "o" / "tables.md").read_text()
    assert "Records by code commit: `ppo` abc1234 (6), def5678+dirty (1), unknown (1)." in table
    assert main([*args, "--allow-dirty"]) == 0
    body = doc.read_text()
    assert "Records of uncommitted or unknown code in these rows: `ppo` def5678+dirty (1), `ppo` unknown (1)." in body
    clean = [dict(r, code="abc1234") for r in recs]
    src.write_bytes(gzip.compress("".join(json.dumps(r) + "\n" for r in clean).encode()))
    assert main([*args[:-4], "--out", str(tmp_path / "c"), "--update-docs", str(doc)]) == 0
    assert "uncommitted or unknown" not in doc.read_text()


def test_a_generated_section_replaces_only_its_own_block(tmp_path) -> None:
    from benchmarks.report import update_section

    doc = tmp_path / "results.md"
    update_section(doc, "first", "soak")  # no file yet: created with the block
    doc.write_text("# Results\n\n" + doc.read_text().lstrip() + "\nafter\n")
    update_section(doc, "second", "soak")
    update_section(doc, "tables", "paper-tables")  # another name: appended, the soak block kept
    body = doc.read_text()
    assert body.startswith("# Results\n\n<!-- soak:begin -->\nsecond\n<!-- soak:end -->\n\nafter\n")
    assert "first" not in body
    assert body.rstrip().endswith("<!-- paper-tables:begin -->\ntables\n<!-- paper-tables:end -->")

"""``mjbalance bench``: the document has every rate and the speedup bound is consistent (no timing asserted)."""

import math

from mjbalance.bench.simulation import BenchConfig, run_bench


def test_bench_document_small():
    doc = run_bench(BenchConfig(n_cases=4, nthread=1, horizon_s=0.1, naive_cases=2, repeats=1))
    for key in (
        "closed_loop_steps_per_s",
        "open_loop_steps_per_s",
        "naive_steps_per_s",
        "physics_only_steps_per_s",
        "ratio_to_open_loop",
        "speedup_over_naive",
        "speedup_bound",
        "fraction_of_speedup_bound",
    ):
        assert math.isfinite(doc[key]) and doc[key] > 0, key
    assert doc["physics_steps_per_case"] == 50
    # the bound is nthread x (physics-only rate) / (naive rate), the fraction is the speedup over the bound
    assert math.isclose(doc["speedup_bound"], 1 * doc["physics_only_steps_per_s"] / doc["naive_steps_per_s"])
    assert math.isclose(doc["fraction_of_speedup_bound"], doc["speedup_over_naive"] / doc["speedup_bound"])


def test_bench_online_document_small():
    """``bench --online``: both controllers timed on the same batch; the per-case-second figures and the ratio agree
    with the wall times (no timing asserted)."""
    from mjbalance.bench.online import bench_online

    doc = bench_online(n_cases=2, horizon_s=0.2, repeats=1)
    for key in ("online_wall_s", "oracle_wall_s", "online_to_oracle"):
        assert math.isfinite(doc[key]) and doc[key] > 0, key
    assert math.isclose(doc["online_s_per_case_second"], doc["online_wall_s"] / (2 * 0.2))
    assert math.isclose(doc["online_to_oracle"], doc["online_wall_s"] / doc["oracle_wall_s"])
    assert doc["balanced"] == {"online": 2, "oracle": 2}


def test_bench_report_document(monkeypatch, tmp_path):
    """``bench --report``: one wall and CPU time and the load per command, for the commands asked (stubs stand in
    for the minutes-long runs; no timing asserted beyond wall >= the stub's sleep)."""
    import time

    import mjbalance.analysis.table1 as t1
    import mjbalance.bench.report as br

    calls = []
    monkeypatch.setattr(t1, "table1", lambda search="stored": calls.append(("table1", search)) or time.sleep(0.2))
    monkeypatch.setattr(br, "make_report", lambda cfg, progress: calls.append(("report", cfg.quick, cfg.out_dir)))
    doc = br.bench_report(out_dir=tmp_path)
    assert calls == [("table1", "stored"), ("report", True, tmp_path / "quick"), ("report", False, tmp_path / "full")]
    assert doc["cores"] >= 1 and doc["table1_s"] >= 0.2
    for key in ("table1", "report_quick", "report"):
        assert doc[f"{key}_s"] >= 0 and doc[f"{key}_cpu_s"] >= 0 and len(doc[f"{key}_load"]) == 2
    assert "report_s" not in br.bench_report(full=False, out_dir=tmp_path)
    calls.clear()
    doc = br.bench_report(full=False, quick=False, table1_full=True, out_dir=tmp_path)
    assert calls == [("table1", "stored"), ("table1", "full")] and doc["table1_full_s"] >= 0.2

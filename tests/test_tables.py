"""Table 1 from records: statistics, bold by paired t-test, formats, paper values, RESULTS.md."""

import csv
import io
import json
import os

import numpy as np
import pytest
from scipy import stats

from koopman_place.experiments import report as results_report, tables


def _rec(system, abs_, arg, method, seed, mae, profile="quick"):
    return {"id": f"{system}-{method}-{abs_}-{arg}-{seed}-{profile}", "status": "ok",
            "system": system, "method": method, "seed": seed, "profile": profile,
            "target": {"abs": abs_, "arg": arg}, "mae": mae, "wall_time": 1.0}


def _records(values, system="vanderpol", target=(1.0, 0.1)):
    """values: method -> list of per-seed MAE."""
    return [_rec(system, target[0], target[1], m, s, v)
            for m, vals in values.items() for s, v in enumerate(vals)]


def test_paper_table_is_packaged():
    ref = tables.load_paper_table()
    assert len(ref) == 4 * 6 * 4
    assert ref[("vanderpol", 1.0, 0.0, "rl")] == (0.002, 0.001, True)
    assert sum(b for (_, _, _, m), (_, _, b) in ref.items() if m == "koopman") == 21


def test_mean_se_and_paired_bold():
    rng = np.random.default_rng(0)
    best = 0.01 + 0.001 * rng.standard_normal(10)
    values = {"koopman": best,
              "sl": best + 0.0002 * rng.standard_normal(10),    # not different
              "sn": best + 0.05,                                 # clearly worse
              "rl": [0.2]}                                       # one seed: p is NaN
    rows = tables.table_rows(_records(values))
    assert len(rows) == 1
    c = rows[0].cells
    assert c["koopman"].mean == pytest.approx(np.mean(best))
    assert c["koopman"].se == pytest.approx(np.std(best, ddof=1) / np.sqrt(10))
    best_method = min(("koopman", "sl"), key=lambda m: c[m].mean)
    other = "sl" if best_method == "koopman" else "koopman"
    assert c[best_method].bold and np.isnan(c[best_method].p_value)
    assert c[other].p_value == pytest.approx(
        stats.ttest_rel(values[other], values[best_method]).pvalue)
    assert c[other].bold
    assert not c["sn"].bold and c["sn"].p_value < 0.05
    assert c["rl"].n == 1 and np.isnan(c["rl"].se) and c["rl"].bold
    assert (c["koopman"].paper_mae, c["koopman"].paper_se, c["koopman"].paper_bold) \
        == (0.004, 0.0, True)


def test_pairing_is_by_seed():
    # A constant offset per seed is significant when paired, not when unpaired.
    base = np.array([0.1, 0.3, 0.5, 0.7, 0.9])
    recs = _records({"koopman": base, "sl": base + 0.01})
    rows = tables.table_rows(recs)
    assert rows[0].cells["sl"].p_value < 1e-6 and not rows[0].cells["sl"].bold
    shuffled = [dict(r, seed=(r["seed"] + 2) % 5) if r["method"] == "sl" else r for r in recs]
    assert tables.table_rows(shuffled)[0].cells["sl"].bold


def test_rows_follow_the_paper_order_and_ignore_failures():
    recs = (_records({"koopman": [0.1, 0.2]}, "rossler", (1.0, 0.0))
            + _records({"koopman": [0.1, 0.2]}, "vanderpol", (0.92, 0.2))
            + _records({"koopman": [0.1, 0.2]}, "vanderpol", (1.0, 0.3)))
    recs.append(dict(_rec("vanderpol", 1.0, 0.3, "sl", 0, None), status="failed"))
    rows = tables.table_rows(recs)
    assert [(r.system, r.abs_lambda, r.arg_lambda) for r in rows] == [
        ("vanderpol", 1.0, 0.3), ("vanderpol", 0.92, 0.2), ("rossler", 1.0, 0.0)]
    assert rows[0].cells["sl"].n == 0


def test_mixed_configurations_are_refused_unless_filtered():
    recs = _records({"koopman": [0.1]}) + [_rec("vanderpol", 1.0, 0.1, "koopman", 0, 0.2,
                                                profile="paper")]
    with pytest.raises(ValueError, match="mixes sweeps"):
        tables.table_rows(recs)
    assert tables.table_rows(recs, profile="paper")[0].cells["koopman"].mean == 0.2


def test_formats():
    rng = np.random.default_rng(1)
    values = {m: 0.05 + 0.01 * rng.random(5) for m in tables.METHOD_ORDER}
    values["koopman"] = values["koopman"] - 0.04
    rows = tables.table_rows(_records(values) + _records(values, "duffing", (0.92, 0.2)))
    md = tables.format_markdown(rows)
    assert "(a) Van der Pol" in md and "(b) Duffing" in md
    assert "| 1.00 | 0.1 | **" in md
    assert "(**0.004 ± 0.000**)" in md              # the paper's bold Ours value
    assert "(0.005 ± 0.000)" in md                  # the paper's SL value
    assert "(**0.042 ± 0.001**)" in md              # Duffing 0.92: the paper's best is SL
    tex = tables.format_latex(rows)
    assert "\\toprule" in tex and "\\bottomrule" in tex and "\\multicolumn{2}{c}{Ours}" in tex
    assert "{\\bfseries" in tex
    assert "\\multicolumn" not in tables.format_latex(rows, paper=False)
    parsed = list(csv.DictReader(io.StringIO(tables.format_csv(rows))))
    assert len(parsed) == 2 * len(tables.METHOD_ORDER)
    first = parsed[0]
    assert first["method"] == "koopman" and first["bold"] == "1" and first["n_seeds"] == "5"
    assert float(first["mae"]) == pytest.approx(np.mean(values["koopman"]), rel=1e-5)
    assert first["paper_mae"] == "0.004"
    with pytest.raises(ValueError):
        tables.format_table(rows, "html")


def test_comparison_summary():
    recs = (_records({"koopman": [0.001] * 3, "rl": [0.5] * 3}, "vanderpol", (1.0, 0.1))
            + _records({"koopman": [0.30, 0.31, 0.29], "rl": [0.1, 0.11, 0.09]}, "vanderpol",
                       (1.0, 0.3)))
    s = tables.comparison_summary(tables.table_rows(recs))
    assert s["n_rows"] == 2 and s["bold"]["koopman"] == 1 and s["bold"]["rl"] == 1
    assert s["paper_bold"]["koopman"] == 2
    [w] = s["worse_than_paper"]
    assert (w["system"], w["abs"], w["arg"]) == ("vanderpol", 1.0, 0.3)
    assert w["paper_mae"] == 0.068 and w["beyond_2se"]
    assert s["cells_worse"]["koopman"] == (1, 2)


def _results_dir(tmp_path):
    out = tmp_path / "res"
    (out / "runs").mkdir(parents=True)
    for r in _records({"koopman": [0.01, 0.02], "sl": [0.03, 0.04]}):
        (out / "runs" / f"{r['id']}.json").write_text(json.dumps(r))
    return out


def test_results_markdown_reads_the_discussion_from_its_own_file(tmp_path):
    out = _results_dir(tmp_path)
    text = results_report.results_markdown(str(out))
    assert "do not edit by hand" in text and "## Summary (generated)" in text
    assert "Ours is bold in 1 of 1 rows" in text and "No discussion yet" in text
    assert "<!-- BEGIN DISCUSSION" in text and "<!-- END DISCUSSION -->" in text
    (out / "discussion.md").write_text("Our SL is better than the paper's because ...\n")
    text = results_report.results_markdown(str(out))
    assert "Our SL is better than the paper's because ..." in text
    other = tmp_path / "elsewhere.md"
    other.write_text("Written elsewhere.")
    assert "Written elsewhere." in results_report.results_markdown(str(out), discussion=str(other))
    assert os.path.exists(out / "discussion.md")


def test_compare_sweeps_finds_the_cells_that_moved():
    from koopman_place.experiments import analysis
    rng = np.random.default_rng(0)
    base = {"koopman": 0.01 + 0.001 * rng.standard_normal(10),
            "sl": 0.05 + 0.001 * rng.standard_normal(10)}
    moved = {"koopman": base["koopman"] + 0.0001, "sl": base["sl"] + 0.02}   # sl: far beyond
    old = tables.table_rows(_records(base), paper=False)
    new = tables.table_rows(_records(moved), paper=False)
    res = analysis.compare_sweeps(old, new, ["koopman", "sl"])
    assert res["n"] == 2
    assert [(e[1], round(e[3] - e[2], 6)) for e in res["beyond"]] == [("sl", 0.02)]
    (label, m, mo, mn, z), = res["within"]
    assert m == "koopman" and abs(z - 0.0001 / np.hypot(*[
        np.std(v, ddof=1) / np.sqrt(10) for v in (base["koopman"], moved["koopman"])])) < 1e-9
    text = "\n".join(analysis.compare_lines(res))
    assert "Beyond 2 combined standard errors: 1" in text and "SL" in text

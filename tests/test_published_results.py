"""The published paper-reproduction numbers agree with the run records they came from.

`docs/results/runs/<name>/` holds each finished configuration's config.json, summary.json and metrics.csv
(copied there by `experiments.paper_offline --report`); `docs/results/results.json` is the report built
from them; docs/results.md and README quote it. These tests recompute the report from the records and the
records' final returns from their own per-seed evaluation logs, so that a hand edit, a stale report or a
table that no longer matches its run fails here. They read files only: no JAX program is compiled.
"""
from __future__ import annotations

import csv
import json
from collections import Counter
import math
import pathlib
import re
import shutil

import numpy as np
import pytest

from nail_jax.plotting import pyplot
from nail_jax.stats import mean_ci95, normalized_score

ROOT = pathlib.Path(__file__).resolve().parents[1]
REPORT = ROOT / "docs" / "results"
RECORDS = sorted(p for p in (REPORT / "runs").iterdir() if p.is_dir())
METHOD_NAMES = {"bc": "BC", "onail": "O-NAIL", "valuedice": "ValueDice"}


def _rows() -> dict[str, dict]:
    return {r["name"]: r for r in json.loads((REPORT / "results.json").read_text())}


def _grid_size() -> int:
    """The number of configurations in the paper's grid (methods x envs x demos, plus the ablation at 50)."""
    from experiments import paper_offline

    return sum(1 for _ in paper_offline.configurations(paper_offline.METHODS, paper_offline.ENVS,
                                                        paper_offline.DEMOS, [max(paper_offline.DEMOS)]))


def _number(text: str) -> float:
    return float(text.replace("−", "-").replace(",", ""))


def _final_evaluation(record: pathlib.Path) -> dict[int, float]:
    """Seed -> stochastic return at the last evaluation of a run record's metrics.csv."""
    with open(record / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    last = max(int(r["eval_index"]) for r in rows)
    return {int(r["seed"]): float(r["return_stochastic"]) for r in rows if int(r["eval_index"]) == last}


def test_records_exist():
    assert len(RECORDS) >= 30, f"expected the committed run records under {REPORT / 'runs'}, found {len(RECORDS)}"


def test_summaries_agree_with_their_evaluation_logs():
    """Each record's summary.json has as per-seed final returns the last evaluation row of each seed in its
    metrics.csv (which rounds to 6 significant digits), and its mean, interval and normalised score follow
    from them."""
    for record in RECORDS:
        summary = json.loads((record / "summary.json").read_text())
        final = _final_evaluation(record)
        per_seed = np.asarray(summary["per_seed_final_return"])
        assert len(final) == summary["num_seeds"] == len(per_seed), record.name
        np.testing.assert_allclose([final[s] for s in sorted(final)], per_seed, rtol=1e-5, atol=1e-2,
                                   err_msg=record.name)
        mean, ci = mean_ci95(per_seed)
        scores = normalized_score(per_seed, summary["expert_return"], summary["random_return"])
        score, score_ci = mean_ci95(scores)
        for key, value in (("final_return_mean", mean), ("final_return_ci95", ci), ("normalized_score", score),
                           ("normalized_score_ci95", score_ci)):
            assert summary[key] == pytest.approx(value, rel=1e-9, abs=1e-9), (record.name, key)


def test_report_regenerates_from_the_records(tmp_path):
    """`paper_offline --report-only` over an empty grid folder rebuilds results.json from the records (and
    the carried-forward rows of the committed results.json) exactly as committed."""
    from experiments import paper_offline

    report = tmp_path / "report"
    shutil.copytree(REPORT / "runs", report / "runs")
    shutil.copy(REPORT / "results.json", report / "results.json")
    paper_offline.main(["--report-only", "--out", str(tmp_path / "no-grid"), "--report", str(report)])
    again = {r["name"]: r for r in json.loads((report / "results.json").read_text())}
    committed = _rows()
    assert sorted(again) == sorted(committed)
    for name, row in committed.items():
        for key, value in row.items():
            if isinstance(value, float) and math.isfinite(value):
                assert again[name][key] == pytest.approx(value, rel=1e-9), (name, key)
            else:
                assert again[name][key] == value, (name, key)
    for record in RECORDS:  # a record's summary is what its report row says
        summary = json.loads((record / "summary.json").read_text())
        row = committed[record.name]
        assert row["normalized_score"] == pytest.approx(summary["normalized_score"], rel=1e-9)
        assert row["final_return_mean"] == pytest.approx(summary["final_return_mean"], rel=1e-9)


def test_summary_figure_draws_every_final_score():
    """summary.png's panels hold, per environment, one point with its 95% interval for every (demos, arm) of
    results.json, at that number of demos, and nothing else."""
    from experiments.paper_offline import SUMMARY_ARMS, final_scores, summary_figure

    rows = list(_rows().values())
    score = final_scores(rows)
    arm_of = {label: arm for arm, label, _, _ in SUMMARY_ARMS}
    fig = summary_figure(rows)
    drawn = {}
    for ax in fig.axes:
        ks = [int(t.get_text()) for t in ax.get_xticklabels()]
        for bars in ax.containers:  # one errorbar container per arm
            x, y = bars.lines[0].get_data()
            (segments,) = bars.lines[2]
            for xi, yi, seg in zip(x, y, segments.get_segments()):
                k = ks[int(round(xi))]
                assert abs(xi - round(xi)) < 0.4, (ax.get_title(), xi)  # next to its own number of demos
                drawn[(ax.get_title(), k, arm_of[bars.get_label()])] = (yi, (seg[1][1] - seg[0][1]) / 2)
    pyplot().close(fig)
    assert sorted(drawn) == sorted(score)
    for key, (mean, half) in score.items():
        assert drawn[key] == pytest.approx((mean, half), rel=1e-9, abs=1e-12), key


def test_results_page_table_quotes_the_report():
    """Every row of docs/results.md's tables (the main one and the ablation's, whose few-updates arm is
    "O-NAIL 1/5") carries its configuration's score and return as results.json has them, rounded as printed;
    and every configuration of results.json has a row."""
    by_key = {(r["env"], r["num_demos"], METHOD_NAMES[r["algorithm"]]
               + (" 1/5" if r.get("variant", "paper") == "few-updates" else "")): r for r in _rows().values()}
    pattern = re.compile(r"^\| (\w+) \| (\d+) \| (BC|ValueDice|O-NAIL|O-NAIL 1/5) \| (\d+) \| "
                         r"([−\d.]+) ± ([\d.]+) \| ([−\d.,]+) ± ([\d.,]+) \|")
    seen = set()
    for line in (ROOT / "docs" / "results.md").read_text().splitlines():
        m = pattern.match(line)
        if not m:
            continue
        env, demos, method, seeds = m.group(1), int(m.group(2)), m.group(3), int(m.group(4))
        row = by_key[(env, demos, method)]
        assert seeds == row["num_seeds"], line
        assert _number(m.group(5)) == pytest.approx(row["normalized_score"], abs=5e-4 + 1e-9), line
        assert _number(m.group(6)) == pytest.approx(row["normalized_score_ci95"], abs=5e-4 + 1e-9), line
        assert _number(m.group(7)) == pytest.approx(row["final_return_mean"], abs=0.05 + 1e-6), line
        assert _number(m.group(8)) == pytest.approx(row["final_return_ci95"], abs=0.05 + 1e-6), line
        seen.add((env, demos, method))
    assert seen == set(by_key), f"configurations without a row in docs/results.md: {sorted(set(by_key) - seen)}"


def test_readme_table_quotes_the_report():
    """README's per-environment rows (O-NAIL's, BC's and ValueDice's scores at 1 / 4 / 16 / 50 demos, and the
    1 / 5 ablation's at 50) match results.json; a "–" stands exactly where results.json has no row."""
    rows = _rows()
    text = (ROOT / "README.md").read_text()
    checked = 0
    for env in ("halfcheetah", "hopper", "walker2d", "ant"):
        m = re.search(rf"^\| {env} \| ([−\d. /]+) \| ([−\d. /]+) \| ([−–\d. /]+) \| ([−–\d.]+) \|", text, re.M)
        assert m, f"README has no results row for {env}"
        cells = [(f"{method}-{env}-{demos}demos", quoted)
                 for method, cell in (("onail", m.group(1)), ("bc", m.group(2)), ("valuedice", m.group(3)))
                 for demos, quoted in zip((1, 4, 16, 50), cell.split(" / "), strict=True)]
        cells.append((f"onail-{env}-50demos-few-updates", m.group(4)))
        for name, quoted in cells:
            if quoted.strip() == "–":
                assert name not in rows, f"README says {name} has not run, but results.json has it"
            else:
                assert _number(quoted) == pytest.approx(rows[name]["normalized_score"], abs=5e-4 + 1e-9), name
            checked += 1
    assert checked == 52


def test_counts_of_configurations_run_match_the_report():
    """The counts README and docs/results.md give (N of the grid's 52 run; the last 52 - N open, or all 52
    run once N = 52) are the report's: a new configuration's row cannot land without its count being updated."""
    total = _grid_size()
    run = len(_rows())
    readme = (ROOT / "README.md").read_text()
    page = (ROOT / "docs" / "results.md").read_text()
    assert total == 52
    assert f"**Results{' so far' if run < total else ''}: {run} of {total} configurations**" in readme
    assert f"{run} of {total} configurations run" in readme  # the Status table
    still_open = re.findall(r"the last (\d+) of\s+the paper\s+reproduction's (\d+) configurations", readme)
    if run < total:
        assert (str(total - run), str(total)) in still_open, still_open
    else:  # complete: the introduction says so, and no sentence still counts configurations as open
        assert re.search(rf"All {total} of\s+the paper\s+reproduction's configurations have run", readme)
        assert not still_open, still_open
    assert f"**{run} have been run**" in page


def test_results_page_summary_counts_the_verdicts():
    """docs/results.md's "In short" paragraph counts O-NAIL's wins, ties and losses against BC and ValueDice as
    `paper_offline.verdict` calls them from results.json."""
    from experiments.paper_offline import final_scores, verdict

    rows = _rows()
    score = final_scores(rows.values())
    counts = {other: Counter(verdict(s, score[(env, k, other)]) for (env, k, arm), s in score.items()
                             if arm == "onail" and (env, k, other) in score)
              for other in ("bc", "valuedice")}
    page = " ".join((ROOT / "docs" / "results.md").read_text().split())
    bc, vd = counts["bc"], counts["valuedice"]
    assert (f"against BC, O-NAIL wins {bc['wins']} of the {sum(bc.values())} comparisons" in page
            and f"ties {bc['ties']} and loses {bc['loses']}" in page), bc
    so_far = " run so far" if len(rows) < _grid_size() else ""  # none left once the whole grid has run
    assert re.search(rf"against ValueDice it wins {vd['wins']} of the {sum(vd.values())}{so_far}(?: \([^)]*\))?,"
                     rf" ties {vd['ties']} and loses {vd['loses']}\b", page), vd

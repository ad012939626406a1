"""One definition per metric: the table ``storm_airspace.METRICS`` and what reads it."""

import ast
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import storm_airspace
import torch
from storm_airspace import FINAL_OUTCOMES, METRICS, Metric, Outcome

from torchrl_maf.envs import make_config
from torchrl_maf.evaluation import EPISODE_KEYS, OUTCOME_KEYS, evaluate, per_run_rates
from torchrl_maf.evaluation import paired as paired_module
from torchrl_maf.evaluation import report as report_module
from torchrl_maf.evaluation import stats as stats_module
from torchrl_maf.evaluation import tally as tally_module
from torchrl_maf.evaluation.methods import resolve_method
from torchrl_maf.evaluation.stats import episode_outcomes, wilson_interval
from torchrl_maf.training import metrics as training_metrics
from torchrl_maf.training.state import LOGGED

#: 12 aircraft-runs: 5 reached, 3 aircraft LOS, 2 storm LOS, 1 left, 1 timeout
CODES = np.array([1, 2, 1, 3, 1, 2, 4, 1, 5, 3, 2, 1])
HAND = {"reached": 5, "aircraft_los": 3, "storm_los": 2, "left_airspace": 1, "timeout": 1}


def test_the_table_covers_the_outcome_partition_once():
    singles = [m for m in METRICS if len(m.outcomes) == 1]
    assert [m.outcomes[0] for m in singles] == list(FINAL_OUTCOMES)
    assert [m.key for m in singles] == list(OUTCOME_KEYS)
    assert len({m.key for m in METRICS}) == len({m.result_key for m in METRICS}) == len(METRICS)
    assert Metric.from_key("los").outcomes == (Outcome.AIRCRAFT_LOS, Outcome.STORM_LOS)
    with pytest.raises(ValueError, match="unknown metric 'nope'"):
        Metric.from_key("nope")
    with pytest.raises(ValueError, match="final outcomes"):
        Metric("flying", "flying", (Outcome.FLYING,))
    assert storm_airspace.METRICS is METRICS


def test_every_reader_takes_its_keys_from_the_table():
    logged = [m.key for m in METRICS if m.logged]
    # the training log (progress.csv columns) and the training rates dicts
    assert LOGGED == ("episode_reward", *logged, "cost_rate")
    assert list(training_metrics._rates(CODES)) == logged
    assert list(training_metrics._rates(np.array([], dtype=np.int64))) == logged
    # the result schema: rates, per-episode keys and their descriptions
    assert EPISODE_KEYS == {m.episode_key: m.episode_doc for m in METRICS if m.episode_key}
    res = evaluate(resolve_method("straight"), config=make_config(preset="paper-n4"), n_runs=2)
    assert list(res.rates) == [m.result_key for m in METRICS]
    assert list(res.episode_counts) == list(EPISODE_KEYS)
    rates, _ = training_metrics.final_evaluation(
        resolve_method("straight"), config=make_config(preset="paper-n4"), n_runs=2, seed=0,
        method="straight",
    )  # fmt: skip
    assert list(rates) == logged
    # the report's columns: the headings are the table's titles
    md = report_module.render_report([res])
    heads = {m.title for m in METRICS}
    assert {"Aircraft LOS", "Storm LOS", "Goal reach"} <= heads
    assert f"| {' | '.join(m.count_title for m in METRICS if m.count_title)} |" in md
    assert (
        "| Aircraft LOS % | Storm LOS % | Goal reach % |"
        in report_module._table2_family([res], "paper")[4]
    )
    assert "Left / timeout %" in report_module._table2_family([res], "paper")[4]


def test_a_rate_through_the_table_is_the_hand_count():
    n = CODES.size
    for m in METRICS:
        c = sum(HAND[o.key] for o in m.outcomes)
        assert m.count(HAND) == c
        assert m.rate(CODES) == pytest.approx(c / n)
        assert int(m.hits(CODES).sum()) == c
        assert int(m.hits(torch.as_tensor(CODES)).sum()) == c
        assert m.rate_from_counts(HAND, n) == m.rate(CODES)  # the same float
    r = training_metrics._rates(CODES)
    assert r == {
        "reached": 5 / 12,
        "aircraft_los": 3 / 12,
        "storm_los": 2 / 12,
        "los": 3 / 12 + 2 / 12,  # the sum of the two rates, as the log always wrote it
    }
    assert training_metrics._rates_from_counts(HAND, n) == r


def test_the_table_imports_neither_numpy_nor_torch():
    tree = ast.parse(Path(storm_airspace.__file__).with_name("metrics.py").read_text())
    names = {(n.module if isinstance(n, ast.ImportFrom) else a.name)
             for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom))
             for a in n.names}  # fmt: skip
    assert names == {"__future__", "collections.abc", "dataclasses", "typing", "outcomes"}


#: a metric the shipped table does not have: left airspace or timed out
ENDED = Metric(
    "ended",
    "ended",
    (Outcome.LEFT_AIRSPACE, Outcome.TIMEOUT),
    result_key="total_ended",
    episode_key="any_ended",
)


def test_the_evaluation_numbers_come_from_the_table():
    grid = CODES.reshape(3, 4)  # 3 runs of 4 aircraft
    # the per-episode counts: the table's episode keys, in its order, all or any aircraft
    ep = episode_outcomes(grid)
    assert list(ep) == [m.episode_key for m in METRICS if m.episode_key] == list(EPISODE_KEYS)
    for m in METRICS:
        if m.episode_key:
            runs = [[int(c) in m.outcomes for c in row] for row in grid]
            assert ep[m.episode_key] == sum(map(all if m.episode_all else any, runs))
    # the stored rates: one per metric, its count (summed over its outcomes) over the total
    res = evaluate(resolve_method("straight"), config=make_config(preset="paper-n4"), n_runs=3)
    n = res.n_runs * res.n_aircraft
    want = {}
    for m in METRICS:
        c = m.count(res.counts)
        lo, hi = wilson_interval(c, n)
        want[m.result_key] = {"rate": c / n, "ci_low": lo, "ci_high": hi}
    assert res.rates == want and list(res.rates) == list(want)
    # the per-run rates of paired comparisons: any result key, through the metric's outcomes
    o = np.array([[int(c) for c in r] for r in res.extra["outcomes"]])
    for m in METRICS:
        assert per_run_rates(res, m.result_key).tolist() == m.hits(o).mean(-1).tolist()
    with pytest.raises(ValueError, match="unknown key 'los'") as e:
        per_run_rates(res, "los")  # the training log's key, not a result key
    assert str(e.value).endswith(str(sorted(m.result_key for m in METRICS)))


def test_a_metric_added_to_the_table_reaches_the_evaluation(monkeypatch):
    table = (*METRICS, ENDED)
    grid = CODES.reshape(3, 4)
    monkeypatch.setattr(stats_module, "METRICS", table)
    ep = episode_outcomes(grid)
    assert list(ep) == [*EPISODE_KEYS, "any_ended"] and ep["any_ended"] == 2
    monkeypatch.setattr(stats_module, "METRICS", METRICS)
    # the tally writes its rate after the shipped ones (the per-episode keys stay the schema's);
    # reached or timed out, so that the rate is not 0
    ended = replace(ENDED, outcomes=(Outcome.REACHED, Outcome.TIMEOUT), episode_key=None)
    monkeypatch.setattr(tally_module, "METRICS", (*METRICS, ended))
    res = evaluate(resolve_method("straight"), config=make_config(preset="paper-n4"), n_runs=3)
    assert list(res.rates) == [*(m.result_key for m in METRICS), "total_ended"]
    c = res.counts["reached"] + res.counts["timeout"]
    assert c > 0 and res.rates["total_ended"]["rate"] == c / (3 * res.n_aircraft)
    # paired comparisons accept its result key
    monkeypatch.setattr(paired_module, "METRICS", (*METRICS, ended))
    o = np.array([[int(ch) for ch in r] for r in res.extra["outcomes"]])
    assert per_run_rates(res, "total_ended").tolist() == np.isin(o, (1, 5)).mean(-1).tolist()


def _spelled(path: Path) -> set[str]:
    """The string constants of a module, less its docstrings and argument defaults."""
    tree = ast.parse(path.read_text())
    skip = set()
    for node in ast.walk(tree):
        scope = isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef))
        if scope and ast.get_docstring(node) is not None:
            skip.add(id(node.body[0].value))
        if isinstance(node, ast.FunctionDef):
            skip |= {id(d) for d in (*node.args.defaults, *node.args.kw_defaults) if d}
    return {n.value for n in ast.walk(tree)
            if isinstance(n, ast.Constant) and isinstance(n.value, str) and id(n) not in skip}  # fmt: skip


def test_the_evaluation_spells_no_metric_key():
    keys = {k for m in METRICS for k in (m.key, m.result_key, m.episode_key) if k}
    for mod in (tally_module, stats_module, paired_module):
        assert not _spelled(Path(mod.__file__)) & keys, mod.__name__

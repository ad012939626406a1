"""Pieces the benchmark scripts share: ``--set FIELD=VALUE`` config overrides, an evaluation
method flown behind a filter (``straight+maf``), and the outcome cells of their tables."""

from __future__ import annotations


def outcome_cells(res) -> str:
    """``reach | aircraft LOS | storm LOS | left / timeout | distance ratio`` of an
    EvaluationResult, as markdown table cells (rates in % with 95 % intervals)."""
    from torchrl_maf.evaluation.report import _pct as pct

    return (
        f"{pct(res, 'reached')} | {pct(res, 'aircraft_los')} | {pct(res, 'storm_los')} | "
        f"{res.counts['left_airspace']} / {res.counts['timeout']} | "
        f"{res.distance_ratio['mean']:.2f}"
    )


def add_set_argument(ap, help: str) -> None:
    """Add the repeatable ``--set FIELD=VALUE`` option to an argparse parser."""
    ap.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE", help=help)


def parse_overrides(items: list[str]) -> dict:
    """``["route_length_frac=0.3,0.5", "time_budget=2"]`` -> typed AirspaceConfig overrides
    (:func:`storm_airspace.parse_overrides`); a bad one exits with its one-line error."""
    from storm_airspace import parse_overrides as parse

    try:
        return parse(items)
    except ValueError as err:
        raise SystemExit(str(err)) from None


def behind_filter(method: str, filter_name: str):
    """A factory ``env -> policy``: evaluation method ``method`` behind the action filter
    ``filter_name`` (the package's ``METHOD+FILTER`` form, e.g. ``straight+maf``)."""
    from torchrl_maf.evaluation.methods import resolve_method

    return resolve_method(f"{method}+{filter_name}")

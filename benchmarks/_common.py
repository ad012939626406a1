"""Pieces the benchmark scripts share: ``--set FIELD=VALUE`` config overrides and the
outcome cells of their markdown tables."""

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
    """``["a=1", "b=true", "c=none"]`` -> ``{"a": 1, "b": True, "c": None}``."""
    out = {}
    for item in items:
        key, eq, text = item.partition("=")
        if not eq or not key:
            raise SystemExit(f"--set {item!r} is invalid: expected FIELD=VALUE")
        out[key] = _value(text)
    return out


def _value(text: str):
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    if low in ("none", "null"):
        return None
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text

"""``torchrl-maf report``: Markdown tables shaped like the paper's, and figures, from JSONs.

Example::

    torchrl-maf report docs/results/baselines --out docs/results/baselines.md

Tables: Table 2 (aircraft LOS / storm LOS / goal reach per N and method, the paper's numbers
beside ours), Table 3 (the ``scale-*`` presets), Table 4 (sigma sweeps) and the MAF-Net
ablation, each rate with its 95 % Wilson interval. Figures (PNG, beside the Markdown by
default): grouped bars per N, each sigma sweep, and the trajectories of one run per method.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path

from storm_airspace import METRICS, Metric
from storm_airspace._limits import read_text_limited, yaml_safe_load_limited

from torchrl_maf._text import ArgumentParser, plain

from .labels import PAPER_PRESETS as _PAPER_PRESETS
from .labels import family, method_key, method_label
from .labels import method_order as _order
from .labels import sweeps as _sweeps
from .paper import ABLATION, PAPER_METHOD, TABLE2, TABLE3, TABLE4
from .plots import draw_figures
from .protocol import EvaluationResult

__all__ = ["main", "load_results", "render_report", "method_key", "method_label"]

#: how each scenario family is introduced above its tables
_FAMILY_NOTE = {
    "paper": "paper family (storms independent of routes, routes 0.3-0.5 of the side, "
    "entries leaving twice the straight flight time; presets `paper-*`, `scale-*`)",
    "stress": "stress family (a third of the storms aimed at routes, routes 0.45-0.7 of the "
    "side, entries regardless of route length; presets `stress-*`, called `paper-*` / "
    "`scale-*` in every result written before 2026-12-15)",
    "custom": "custom scenario family",
}


_A, _S, _G, _LEFT, _TIMEOUT = (
    Metric.from_key(k) for k in ("aircraft_los", "storm_los", "reached", "left_airspace", "timeout")
)
#: the rate columns of the paper's tables (aircraft LOS, storm LOS, goal reach), and of the
#: larger airspaces (goal reach first)
_PAPER_RATES = (_A, _S, _G)
_REACH_FIRST = (_G, _A, _S)
#: the per-episode rates of the *Episodes* columns (all reached / any A / any S)
_EPISODE_RATES = (_G, _A, _S)
#: the outcomes summed in Table 2's *Left / timeout* column
_OTHER_OUTCOMES = (_LEFT, _TIMEOUT)
#: the outcome partition in the *All results* table: its count columns
_COUNTS = tuple(m for m in METRICS if m.count_title)


def _heads(metrics: Sequence[Metric]) -> str:
    """The rate columns' headings: ``Aircraft LOS % | Storm LOS % | Goal reach %``."""
    return " | ".join(f"{m.title} %" for m in metrics)


def _pcts(res: EvaluationResult, metrics: Sequence[Metric]) -> str:
    return " | ".join(_pct(res, m.result_key) for m in metrics)


def _base_preset(res: EvaluationResult) -> str | None:
    """``stress-scale-300`` and ``scale-300`` -> ``scale-300``: the paper's setting name."""
    p = res.preset
    return p[len("stress-") :] if p and p.startswith("stress-") else p


def load_results(paths: Iterable[str | Path]) -> list[EvaluationResult]:
    """Result JSONs from files and directories (``DIR/*.json``, not recursive).

    A path that does not exist, a directory without JSON, or a file that is not a valid
    result raises ValueError naming it.
    """
    files: list[Path] = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            found = sorted(p.glob("*.json"))
            if not found:
                raise ValueError(f"directory {str(p)!r} holds no result JSON (*.json)")
            files += found
        elif p.is_file():
            files.append(p)
        else:
            raise ValueError(f"{str(p)!r} is neither a result file nor a directory")
    out = []
    for f in files:
        res = EvaluationResult.load(f)
        res.source_path = Path(f)  # where it was read: a run's own eval.json sits in its folder
        out.append(res)
    return out


def _policy_of(res: EvaluationResult) -> tuple[Path | None, bool]:
    """The policy file a learned result flew and whether it is shipped with the package:
    ``policy:X`` resolved as ``evaluate`` resolves it (now, from the working directory), or
    the ``policy.pt`` beside a run's own ``eval.json``; (None, False) for anything else."""
    from torchrl_maf.policies import POLICY_DIR

    from .methods import policy_file, split_filter

    path = None
    if res.method.startswith("policy:"):
        try:
            base, _ = split_filter(res.method)
            path = policy_file(base[len("policy:") :])
        except ValueError:
            return None, False
    else:
        src = getattr(res, "source_path", None)
        if src is not None and src.name == "eval.json" and (src.parent / "policy.pt").is_file():
            path = src.parent / "policy.pt"
    if path is None:
        return None, False
    return path, path.resolve().parent == Path(POLICY_DIR).resolve()


def _budget(path: Path) -> dict:
    """Iterations, episodes, frames, training seed and wall time of a policy file's training,
    from its ``info`` or, for older files, its run folder (``progress.csv``, ``config.yaml``)."""
    from torchrl_maf.policies import load_policy

    try:
        info = dict(load_policy(path).info or {})
    except (ValueError, OSError):
        return {}
    run = path.parent
    if "iterations" not in info and (run / "progress.csv").is_file():
        its = _max_iteration(run / "progress.csv")
        if its is not None:
            info["iterations"] = its
    if "seed" not in info and (run / "config.yaml").is_file():
        seed = _config_seed(run / "config.yaml")
        if seed is not None:
            info["seed"] = seed
    return info


def _max_iteration(path: Path) -> int | None:
    """The largest ``iteration`` of a run's ``progress.csv``, read a row at a time (the file
    grows with the run); None where it has none or cannot be read: the budget line is a
    courtesy, a broken file beside a policy must not stop the report."""
    import csv

    top = None
    try:
        with path.open(newline="") as f:
            for row in csv.DictReader(f):
                i = row.get("iteration")
                if i not in (None, ""):
                    top = float(i) if top is None else max(top, float(i))
    except (OSError, UnicodeDecodeError, ValueError, csv.Error):
        return None
    return int(top) if top is not None and math.isfinite(top) else None


def _config_seed(path: Path):
    """The ``seed`` of a run's ``config.yaml``, within the input-file limits of
    ``storm_airspace._limits`` (size, nesting, aliases); None where it cannot be read."""
    try:
        cfg = yaml_safe_load_limited(
            read_text_limited(path, what="run config"), where=f"run config {str(path)!r}"
        )
    except (OSError, ValueError):
        return None
    seed = cfg.get("seed") if isinstance(cfg, dict) else None
    return seed if isinstance(seed, int) and not isinstance(seed, bool) else None


def _budgets(results) -> list[str]:
    rows = []
    seen = set()
    for r in sorted(results, key=lambda r: _order(r.method)):
        path, shipped = _policy_of(r)
        if path is None or (r.method, str(path)) in seen:
            continue
        seen.add((r.method, str(path)))
        b = _budget(path)
        get = lambda k, b=b: "—" if b.get(k) is None else f"{b[k]:,}"  # noqa: E731
        wall = f"{b['wall_s'] / 60:.1f}" if isinstance(b.get("wall_s"), (int, float)) else "—"
        where = "**shipped** (torchrl_maf/assets/policies)" if shipped else f"own run `{path}`"
        rows.append(
            f"| {method_label(r.method)} | {where} | {get('iterations')} | {get('episodes')} | "
            f"{get('frames')} | {b.get('seed', '—')} | {wall} |"
        )
    if not rows:
        return []
    return [
        "## Learned policies: training budget",
        "",
        "Each learned row's training, from its policy file (or its run folder): iterations, "
        "training episodes and env frames, the training seed (one run each) and its wall "
        "time. **Shipped** policies come with the package; the others are runs of your own.",
        "",
        "| Method | Policy | Iterations | Episodes | Frames | Training seed | Wall min |",
        "|---|---|---|---|---|---|---|",
        *rows,
        "",
    ]


def _pct(res: EvaluationResult, key: str) -> str:
    r = res.rates[key]
    return f"{100 * r['rate']:.1f} [{100 * r['ci_low']:.1f}, {100 * r['ci_high']:.1f}]"


def _other_head() -> str:
    """Table 2's column of the other outcomes: ``Left / timeout %``."""
    return (" / ".join(m.count_title.lower() for m in _OTHER_OUTCOMES) + " %").capitalize()


def _dr(res: EvaluationResult) -> str:
    d = res.distance_ratio
    if not d.get("n"):
        return "—"
    return f"{d['mean']:.2f} ± {d['sd']:.2f}"


def _fmt_paper(vals: Sequence[float | None]) -> str:
    return " / ".join("—" if v is None else f"{v:g}" for v in vals)


def _dedupe(results: list[EvaluationResult]) -> list[EvaluationResult]:
    # the last file wins for one (method, setting, family, sigma, seed, runs)
    seen = {}
    for r in results:
        setting = r.preset or (r.scenario and "scenario") or "custom"
        seen[(r.method, setting, family(r), r.sigma, r.seed, r.n_runs, r.n_aircraft)] = r
    return list(seen.values())


def _episodes(res: EvaluationResult) -> str:
    e = res.episode_rates
    if not e:
        return "—"
    return " / ".join(f"{100 * e[m.episode_key]['rate']:.1f}" for m in _EPISODE_RATES)


def _table2(results) -> list[str]:
    rows = [r for r in results if r.preset in _PAPER_PRESETS and r.sigma == 0]
    if not rows:
        return []
    out = []
    for fam in sorted({family(r) for r in rows}):
        mine = [r for r in rows if family(r) == fam]
        out += _table2_family(mine, fam)
    return out


def _table2_family(rows, fam: str) -> list[str]:
    out = [
        f"## Table 2: aircraft LOS / storm LOS / goal reach per number of aircraft ({fam} family)",
        "",
        f"Scenarios of the {_FAMILY_NOTE[fam]}. Rates in % of aircraft-runs with 95 % Wilson "
        "intervals; *paper* is the paper's Table 2 row of the same method (aircraft LOS / "
        "storm LOS / goal reach); *episodes* are % of runs in which every aircraft reached / "
        "any aircraft LOS / any storm LOS happened (— for files without per-episode rates).",
        "",
        f"| N | Method | {_heads(_PAPER_RATES)} | Paper (A / S / G) "
        f"| Episodes (all reached / any A / any S) % | {_other_head()} | Distance ratio "
        "| Runs |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(rows, key=lambda r: (r.n_aircraft, _order(r.method))):
        label = PAPER_METHOD.get(method_key(r.method))
        paper = TABLE2.get((r.n_aircraft, label)) if label else None
        other = 100 * sum(r.rate(m.result_key) for m in _OTHER_OUTCOMES)
        out.append(
            f"| {r.n_aircraft} | {method_label(r.method)} | {_pcts(r, _PAPER_RATES)} | "
            f"{_fmt_paper(paper) if paper else '—'} | {_episodes(r)} | {other:.1f} | "
            f"{_dr(r)} | {r.n_runs} |"
        )
    # the paper's rows of methods we have no result for, for reference
    have = {(r.n_aircraft, PAPER_METHOD.get(method_key(r.method))) for r in rows}
    missing = [k for k in sorted(TABLE2) if k not in have and k[0] in {r.n_aircraft for r in rows}]
    if missing:
        out += [
            "",
            "Paper rows without a result here: "
            + "; ".join(f"N={n} {m} {_fmt_paper(TABLE2[(n, m)])}" for n, m in missing)
            + ".",
        ]
    return out + [""]


def _table3(results) -> list[str]:
    rows = [r for r in results if _base_preset(r) in TABLE3 and r.sigma == 0]
    if not rows:
        return []
    out = []
    for fam in sorted({family(r) for r in rows}):
        out += [
            f"## Table 3: larger airspaces (goal reach, {fam} family)",
            "",
            f"Scenarios of the {_FAMILY_NOTE[fam]}. *Paper* is IDDPG-MAF's goal reach in the "
            "paper's Table 3.",
            "",
            f"| Airspace (NM) | N | Method | {_heads(_REACH_FIRST)} | "
            "Episodes (all reached / any A / any S) % | Paper goal reach % (IDDPG-MAF) | Runs |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        mine = [r for r in rows if family(r) == fam]
        for r in sorted(mine, key=lambda r: (TABLE3[_base_preset(r)][0], _order(r.method))):
            side, _, paper = TABLE3[_base_preset(r)]
            out.append(
                f"| {side}×{side} | {r.n_aircraft} | {method_label(r.method)} | "
                f"{_pcts(r, _REACH_FIRST)} | {_episodes(r)} | {paper} | {r.n_runs} |"
            )
        out.append("")
    return out


def _table4(results) -> list[str]:
    sweeps = _sweeps(results)
    if not sweeps:
        return []
    out = [
        "## Table 4: position uncertainty (sigma sweep)",
        "",
        "*Paper* is IDDPG-MAF in the paper's Table 4 (aircraft LOS / storm LOS / goal "
        "reach %, distance ratio).",
        "",
    ]
    for (method, setting), rows in sorted(sweeps.items(), key=lambda kv: _order(kv[0][0])):
        out += [
            f"### {method_label(method)} on {setting} ({family(rows[0])} family)",
            "",
            f"| sigma | {_heads(_PAPER_RATES)} | Distance ratio | "
            "Paper (A / S / G, ratio) | Episodes (all reached / any A / any S) % |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in rows:
            p = TABLE4.get(round(r.sigma, 3))
            paper = f"{_fmt_paper(p[:3])}, {p[3]:.2f} ± {p[4]:.2f}" if p else "—"
            out.append(
                f"| {r.sigma:g} | {_pcts(r, _PAPER_RATES)} | {_dr(r)} | {paper} | {_episodes(r)} |"
            )
        out.append("")
    return out


def _ablation(results) -> list[str]:
    rows = [r for r in results if method_key(r.method) in ABLATION and r.sigma == 0]
    if not rows:
        return []
    out = [
        "## Ablation: MAF-Net heads",
        "",
        "*Paper* values are those the paper's text gives (aircraft LOS / storm LOS / goal "
        "reach %, distance ratio); — where it gives none.",
        "",
        f"| Setting | Variant | {_heads(_PAPER_RATES)} | Distance ratio | "
        "Paper | Episodes (all reached / any A / any S) % |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(rows, key=lambda r: (r.preset or "", _order(r.method))):
        p = ABLATION[method_key(r.method)]
        paper = _fmt_paper(p[:3]) + (f", {p[3]:.2f} ± {p[4]:.2f}" if p[3] is not None else "")
        out.append(
            f"| {r.preset or 'scenario'} | {method_label(r.method)} | "
            f"{_pcts(r, _PAPER_RATES)} | {_dr(r)} | {paper} | {_episodes(r)} |"
        )
    return out + [""]


def _other(results) -> list[str]:
    out = [
        "## All results",
        "",
        "Every result file: the full outcome partition (counts of aircraft-runs), heading "
        "changes per aircraft, decision time per aircraft and step (mean / 95th "
        "percentile), and the evaluation's wall time on the machine that ran it.",
        "",
        "| Method | Setting | sigma | Seed | "
        + " | ".join(m.count_title for m in _COUNTS)
        + " | Heading changes | Decision ms (mean / p95) | Wall s |",
        "|" + "---|" * (4 + len(_COUNTS) + 3),
    ]
    for r in sorted(results, key=lambda r: (r.preset or "", r.sigma, _order(r.method))):
        c, t = r.counts, r.timing
        out.append(
            f"| {method_label(r.method)} | {r.preset or 'scenario'} | {r.sigma:g} | {r.seed} | "
            + " | ".join(str(c[m.key]) for m in _COUNTS)
            + f" | {r.heading_changes['mean']:.1f} | "
            f"{t.get('decision_ms_mean', 0):.3f} / {t.get('decision_ms_p95', 0):.3f} | "
            f"{t.get('wall_s', 0):.1f} |"
        )
    plans = [
        r
        for r in results
        if isinstance(r.timing.get("policy"), dict) and "plan_time_ms_mean" in r.timing["policy"]
    ]
    if plans:
        out += [
            "",
            "Planning time per aircraft plan (FMT*):",
            "",
            "| Setting | Plans | Failed | Mean ms | p95 ms | Max ms |",
            "|---|---|---|---|---|---|",
        ]
        for r in sorted(plans, key=lambda r: (r.preset or "", r.sigma)):
            p = r.timing["policy"]
            out.append(
                f"| {r.preset or 'scenario'} sigma {r.sigma:g} | {p['plans']} | "
                f"{p['failed_plans']} | {p['plan_time_ms_mean']:.1f} | "
                f"{p['plan_time_ms_p95']:.1f} | {p['plan_time_ms_max']:.1f} |"
            )
    return out + [""]


def render_report(
    results: list[EvaluationResult],
    *,
    figures_dir: str | Path | None = None,
    relative_to: str | Path | None = None,
    title: str = "Evaluation report",
    intro: str = "",
    trajectory_preset: str | None = None,
) -> str:
    """The Markdown report; with ``figures_dir`` the figures are drawn and linked.

    Args:
        results: loaded results (see :func:`load_results`).
        figures_dir: where the PNGs go (None: no figures).
        relative_to: the directory the Markdown lives in (figure links are relative to it).
        title, intro: heading and a paragraph under it.
        trajectory_preset: the setting whose run 0 is drawn for every method (default: the
            one flown by the most methods, ties broken by the number of aircraft).
    """
    if not results:
        raise ValueError("no results to report")
    results = _dedupe(results)
    lines = [f"# {title}", ""]
    if intro:
        lines += [intro, ""]
    n_files = len(results)
    lines += [
        f"{n_files} result(s); package version(s) "
        f"{', '.join(sorted({r.version for r in results}))}; seeds "
        f"{', '.join(str(s) for s in sorted({r.seed for r in results}))}.",
        "",
    ]
    for part in (_table2, _table3, _table4, _ablation, _budgets):
        lines += part(results)
    if figures_dir is not None:
        figs = draw_figures(results, Path(figures_dir), trajectory_preset=trajectory_preset)
        if figs:
            base = Path(relative_to) if relative_to is not None else None
            lines += ["## Figures", ""]
            for caption, path in figs:
                link = _relpath(path, base)
                lines += [f"![{caption}]({link})", "", f"*{caption}*", ""]
    lines += _other(results)
    return "\n".join(lines).rstrip() + "\n"


def _relpath(path: Path, base: Path | None) -> str:
    if base is None:
        return path.as_posix()
    import os

    return Path(os.path.relpath(path.resolve(), base.resolve())).as_posix()


def _default_figures(out: Path) -> Path:
    """``results/baselines.md`` -> ``results/baselines_figures/``: beside the Markdown, never
    an input folder (``results/baselines/`` often holds the JSONs)."""
    return out.parent / f"{out.stem}_figures"


def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(prog="torchrl-maf report", description=plain(__doc__, first_line=True))
    p.add_argument("inputs", nargs="+", help="result JSON files or directories of them")
    p.add_argument("--out", required=True, help="the Markdown file to write")
    p.add_argument(
        "--figures",
        default=None,
        help="directory of the PNGs, a folder of their own (default: beside --out, "
        "OUT_STEM_figures/; never an input folder)",
    )
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--title", default="Evaluation report")
    p.add_argument("--intro", default="", help="a paragraph under the title")
    p.add_argument("--intro-file", default=None, help="Markdown put under the title")
    p.add_argument("--trajectory-preset", default=None)
    args = p.parse_args(argv)
    out = Path(args.out)
    try:
        intro = args.intro
        if args.intro_file is not None:
            try:  # at most 16 MiB of UTF-8 text, checked before reading
                text = read_text_limited(args.intro_file, what="--intro-file")
            except FileNotFoundError as err:
                raise ValueError(str(err)) from None
            intro = (intro + "\n\n" + text.strip()).strip()
        results = load_results(args.inputs)
        figs = None if args.no_figures else Path(args.figures or _default_figures(out))
        inputs = {Path(i).resolve() for i in args.inputs if Path(i).is_dir()}
        if figs is not None and figs.resolve() in inputs:
            raise ValueError(
                f"--figures {str(figs)!r} is an input folder: the PNGs go to a folder of their "
                f"own (default {str(_default_figures(out))!r}); pass another --figures"
            )
        text = render_report(
            results,
            figures_dir=figs,
            relative_to=out.parent,
            title=args.title,
            intro=intro,
            trajectory_preset=args.trajectory_preset,
        )
    except ValueError as err:
        print(f"torchrl-maf report: {err}", file=sys.stderr)
        return 2
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(f"wrote {out} ({len(results)} results)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

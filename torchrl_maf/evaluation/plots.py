"""Figures of the report (matplotlib, PNG, headless): bars per N, sigma sweeps, trajectories."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from storm_airspace import FINAL_OUTCOMES, Outcome
from storm_airspace.render import Recording, plot_trajectories

from .labels import PAPER_PRESETS, family, method_label, sweeps
from .labels import method_order as _order
from .protocol import EvaluationResult

__all__ = ["draw_figures", "plot_bars_by_n", "plot_sigma_sweep", "plot_trajectory_panels"]

_RATES = [
    ("aircraft_los", "Aircraft LOS", "#d62728"),
    ("storm_los", "Storm LOS", "#9467bd"),
    ("reached", "Goal reach", "#2ca02c"),
]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _ci(res: EvaluationResult, key: str) -> tuple[float, float, float]:
    r = res.rates[key]
    return 100 * r["rate"], 100 * (r["rate"] - r["ci_low"]), 100 * (r["ci_high"] - r["rate"])


def bar_value(percent: float) -> str:
    """A bar's printed value: whole percents, but a small nonzero rate is never shown as 0.

    Example:
        >>> [bar_value(v) for v in (0.0, 0.5, 3.0, 62.54)]
        ['0', '0.5', '3', '63']
    """
    if percent == 0 or abs(percent) >= 9.95:
        return f"{percent:.0f}"
    return f"{percent:.1f}".removesuffix(".0")


def plot_bars_by_n(results: list[EvaluationResult], path: Path) -> Path:
    """One panel per number of aircraft; per method the three rates with 95 % intervals."""

    plt = _plt()
    ns = sorted({r.n_aircraft for r in results})
    widest = max(sum(r.n_aircraft == n for r in results) for n in ns)
    if widest > 8:  # many methods: one wide panel per N, stacked, so the labels stay apart
        fig, grid = plt.subplots(
            len(ns), 1, figsize=(0.62 * widest + 1.6, 3.4 * len(ns) + 0.8), sharey=True,
            squeeze=False,
        )  # fmt: skip
        axes = [grid[i][0] for i in range(len(ns))]
    else:
        fig, grid = plt.subplots(
            1, len(ns), figsize=(4.2 * len(ns) + 0.6, 4.0), sharey=True, squeeze=False
        )
        axes = list(grid[0])
    for ax, n in zip(axes, ns, strict=True):
        rows = sorted([r for r in results if r.n_aircraft == n], key=lambda r: _order(r.method))
        x = np.arange(len(rows))
        width = 0.26
        for k, (key, label, colour) in enumerate(_RATES):
            vals = np.array([_ci(r, key) for r in rows])
            ax.bar(
                x + (k - 1) * width,
                vals[:, 0],
                width,
                yerr=vals[:, 1:].T,
                capsize=2,
                color=colour,
                label=label,
                error_kw={"elinewidth": 0.8},
            )
            for xi, v, up in zip(x + (k - 1) * width, vals[:, 0], vals[:, 2], strict=True):
                ax.text(xi, v + up + 1.0, bar_value(v), ha="center", va="bottom", fontsize=6.5)
        many = len(rows) > 4
        ax.set_xticks(
            x,
            [method_label(r.method) for r in rows],
            rotation=30 if many else 0,
            ha="right" if many else "center",
            rotation_mode="anchor",
        )
        ax.set_title(f"N = {n} aircraft")
        ax.set_ylim(0, 112)
        ax.grid(axis="y", alpha=0.3)
        ax.set_axisbelow(True)
    for ax in axes if widest > 8 else axes[:1]:
        ax.set_ylabel("% of aircraft-runs (95 % Wilson CI)")
    # one legend for all panels, in a row under the title: it never covers a bar
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(
        handles,
        labels,
        loc="upper center",
        ncol=3,
        fontsize=8,
        frameon=False,
        bbox_to_anchor=(0.5, 0.965 if widest > 8 else 0.93),
    )
    runs = sorted({r.n_runs for r in results})
    fig.suptitle(f"Outcome per aircraft, {'/'.join(map(str, runs))} runs per setting")
    fig.tight_layout(rect=(0, 0, 1, 0.95 if widest > 8 else 0.9))
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_sigma_sweep(rows: list[EvaluationResult], path: Path, title: str) -> Path:
    """Rates (with 95 % bands) and distance ratio (mean ± SD) against sigma."""
    plt = _plt()
    rows = sorted(rows, key=lambda r: r.sigma)
    s = np.array([r.sigma for r in rows])
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    for key, label, colour in _RATES:
        v = np.array([[100 * r.rates[key][f] for f in ("rate", "ci_low", "ci_high")] for r in rows])
        a1.plot(s, v[:, 0], "o-", color=colour, label=label, ms=4)
        a1.fill_between(s, v[:, 1], v[:, 2], color=colour, alpha=0.15)
    a1.set_xlabel("position noise sigma")
    a1.set_ylabel("% of aircraft-runs")
    a1.set_ylim(0, 105)
    a1.grid(alpha=0.3)
    a1.legend(fontsize=8)
    dr = np.array([[r.distance_ratio["mean"], r.distance_ratio["sd"]] for r in rows])
    a2.errorbar(s, dr[:, 0], yerr=dr[:, 1], fmt="o-", color="#1f77b4", capsize=3, ms=4)
    a2.set_xlabel("position noise sigma")
    a2.set_ylabel("distance ratio (reached aircraft)")
    a2.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def _draw_run(ax, tr: dict, label: str, config: dict) -> None:
    """One recorded run, drawn by the simulator's trajectory plotter (the demo's figure)."""
    rec = Recording.from_dict(
        tr,
        size_nm=config.get("size_nm"),
        exit_radius_nm=float(config.get("exit_radius_nm", 0.0)),
        dt_s=float(config.get("dt_s", 60.0)),
    )
    counts = rec.outcome_counts()
    summary = ", ".join(f"{counts[o.key]} {o.label}" for o in FINAL_OUTCOMES if counts[o.key])
    plot_trajectories(rec, ax, title=f"{label}\n{summary}", legend=False)
    ax.title.set_fontsize(9)


def plot_trajectory_panels(
    results: list[EvaluationResult], path: Path, title: str, run: str = "0"
) -> Path | None:
    """One panel per method: the same recorded run, each drawn by the simulator's one
    trajectory plotter (:func:`storm_airspace.render.plot_trajectories`); None when no result
    recorded ``run``."""
    plt = _plt()
    rows = [
        r
        for r in sorted(results, key=lambda r: _order(r.method))
        if run in r.extra.get("trajectories", {})
    ]
    if not rows:
        return None
    ncol = min(len(rows), 3)
    nrow = int(np.ceil(len(rows) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.3 * ncol, 4.5 * nrow), squeeze=False)
    for ax in axes.flat[len(rows) :]:
        ax.axis("off")
    for ax, r in zip(axes.flat, rows, strict=False):
        _draw_run(ax, r.extra["trajectories"][run], method_label(r.method), r.config)
        ax.tick_params(labelsize=7)
    fig.suptitle(
        title + "  (▲ entry, ★ exit, ✕ aircraft LOS, ◆ storm LOS, ■ left, ○ timeout; "
        "storms fade from start to end, dashed: buffer at the end)",
        fontsize=9,
    )
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def _pick_run(rows: list[EvaluationResult]) -> str | None:
    """Of the runs every method recorded, the one where the first method (in table order)
    has the most failed flights: a scenario where avoidance matters. Ties: the lowest."""

    rows = sorted(rows, key=lambda r: _order(r.method))
    runs = set.intersection(*(set(r.extra.get("trajectories", {})) for r in rows))
    if not runs:
        return None

    def failures(run: str) -> tuple:
        outcome = rows[0].extra["trajectories"][run]["outcome"]
        return (sum(o != Outcome.REACHED for o in outcome), -int(run))

    return max(runs, key=failures)


def draw_figures(
    results: list[EvaluationResult], out: Path, trajectory_preset: str | None = None
) -> list[tuple[str, Path]]:
    """Every figure the results allow; returns ``(caption, path)`` pairs."""

    out.mkdir(parents=True, exist_ok=True)
    figs = []
    t2 = [r for r in results if r.preset in PAPER_PRESETS and r.sigma == 0]
    families = sorted({family(r) for r in t2})
    for fam in families:  # one figure per scenario family: their numbers do not compare
        name = "bars_by_n.png" if len(families) == 1 else f"bars_by_n__{fam}.png"
        figs.append(
            (
                "Aircraft LOS, storm LOS and goal reach per method and number of "
                f"aircraft, {fam} family (95 % Wilson intervals)",
                plot_bars_by_n([r for r in t2 if family(r) == fam], out / name),
            )
        )
    for (method, setting), rows in sweeps(results).items():
        name = f"sigma_sweep__{method.replace(':', '-')}__{setting}.png"
        title = f"{method_label(method)} on {setting}: position noise sweep"
        figs.append((title, plot_sigma_sweep(rows, out / name, title)))
    presets = sorted(
        {r.preset for r in results if r.preset and r.sigma == 0 and r.extra.get("trajectories")}
    )
    if trajectory_preset is None and presets:
        # the setting flown by the most methods (ties: the most aircraft)
        def score(p):
            n_methods = len({r.method for r in results if r.preset == p and r.sigma == 0})
            return n_methods, PAPER_PRESETS.get(p, 0)

        trajectory_preset = max(presets, key=score)
    if trajectory_preset is not None:
        rows = [r for r in results if r.preset == trajectory_preset and r.sigma == 0]
        run = _pick_run(rows) if rows else None
        if run is not None:
            title = f"Run {run} of {trajectory_preset}, seed {rows[0].seed}"
            p = plot_trajectory_panels(
                rows, out / f"trajectories__{trajectory_preset}.png", title, run=run
            )
            if p is not None:
                figs.append(
                    (
                        title + ": the same scenario flown by each method (of the "
                        "recorded runs, the one where the first method fails most)",
                        p,
                    )
                )
    return figs

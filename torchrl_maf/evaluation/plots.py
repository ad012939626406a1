"""Figures of the report (matplotlib, PNG, headless): bars per N, sigma sweeps, trajectories."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .protocol import EvaluationResult

__all__ = ["draw_figures", "plot_bars_by_n", "plot_sigma_sweep", "plot_trajectories"]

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
    from .report import _order, method_label

    plt = _plt()
    ns = sorted({r.n_aircraft for r in results})
    fig, axes = plt.subplots(
        1, len(ns), figsize=(4.2 * len(ns) + 0.6, 4.0), sharey=True, squeeze=False
    )
    for ax, n in zip(axes[0], ns, strict=True):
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
                ax.text(xi, v + up + 1.0, bar_value(v), ha="center", va="bottom", fontsize=7)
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
    axes[0][0].set_ylabel("% of aircraft-runs (95 % Wilson CI)")
    # one legend for all panels, in a row under the title: it never covers a bar
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(
        handles,
        labels,
        loc="upper center",
        ncol=3,
        fontsize=8,
        frameon=False,
        bbox_to_anchor=(0.5, 0.93),
    )
    runs = sorted({r.n_runs for r in results})
    fig.suptitle(f"Outcome per aircraft, {'/'.join(map(str, runs))} runs per setting")
    fig.tight_layout(rect=(0, 0, 1, 0.9))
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


def _draw_run(ax, tr: dict, label: str) -> None:
    from matplotlib.patches import Ellipse

    pos = np.array(tr["pos"], dtype=float)  # [T, N, 2], NaN when not flying
    sc = np.array(tr["storm_center"], dtype=float)  # [T, S, 2]
    a, b = np.array(tr["storm_a"]), np.array(tr["storm_b"])
    ang = np.degrees(np.array(tr["storm_angle_rad"]))
    buf = tr.get("storm_buffer_nm", 5.0)
    T = pos.shape[0]
    # storms: faint outlines through time, the last one solid, an arrow for the motion
    times = sorted(set(np.linspace(0, T - 1, 6).astype(int).tolist()))
    for k in range(sc.shape[1]):
        for j, t in enumerate(times):
            alpha = 0.12 + 0.5 * j / max(len(times) - 1, 1)
            # matplotlib's angle is counter-clockwise from +x; a compass bearing of the major
            # axis is clockwise from north: angle = 90 - bearing
            ax.add_patch(
                Ellipse(
                    sc[t, k],
                    2 * a[k],
                    2 * b[k],
                    angle=90 - ang[k],
                    color="#7f7f7f",
                    alpha=alpha * 0.6,
                    lw=0,
                )
            )
        t = times[-1]
        ax.add_patch(
            Ellipse(
                sc[t, k],
                2 * (a[k] + buf),
                2 * (b[k] + buf),
                angle=90 - ang[k],
                fill=False,
                ls="--",
                lw=0.6,
                color="#555555",
            )
        )
        ax.annotate(
            "",
            xy=sc[-1, k],
            xytext=sc[0, k],
            arrowprops={"arrowstyle": "->", "color": "#444444", "lw": 0.8},
        )
    colours = __import__("matplotlib").colormaps["tab10"]
    outcome = tr.get("outcome", [1] * pos.shape[1])
    entry, exit_ = np.array(tr["entry"]), np.array(tr["exit"])
    for i in range(pos.shape[1]):
        c = colours(i % 10)
        ax.plot(pos[:, i, 0], pos[:, i, 1], "-", color=c, lw=1.3)
        ax.plot(*entry[i], marker="^", color=c, ms=6)
        ax.plot(*exit_[i], marker="*", color=c, ms=9)
        ok = np.flatnonzero(np.isfinite(pos[:, i, 0]))
        if ok.size and outcome[i] in (2, 3, 4, 5):
            end = pos[ok[-1], i]
            ax.plot(
                *end,
                marker="X",
                color="k" if outcome[i] == 2 else "#9467bd",
                ms=8,
                mec="white",
                mew=0.6,
            )
    names = {1: "reached", 2: "aircraft LOS", 3: "storm LOS", 4: "left", 5: "timeout"}
    counts = {names[o]: int(np.sum(np.array(outcome) == o)) for o in names}
    summary = ", ".join(f"{v} {k}" for k, v in counts.items() if v)
    ax.set_title(f"{label}\n{summary}", fontsize=9)


def plot_trajectories(
    results: list[EvaluationResult], path: Path, title: str, run: str = "0"
) -> Path | None:
    """One panel per method: the tracks of one recorded run, storms over time."""
    from .report import _order, method_label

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
        w, h = r.config["size_nm"]
        _draw_run(ax, r.extra["trajectories"][run], method_label(r.method))
        pad = 0.03 * max(w, h)  # entries and exits sit on the boundary
        ax.set_xlim(-pad, w + pad)
        ax.set_ylim(-pad, h + pad)
        ax.set_aspect("equal")
        ax.set_xlabel("x east (NM)", fontsize=8)
        ax.set_ylabel("y north (NM)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.add_patch(
            __import__("matplotlib").patches.Rectangle((0, 0), w, h, fill=False, lw=0.8, color="k")
        )
    fig.suptitle(
        title + "  (▲ entry, ★ exit, ✕ end of a failed flight; storms fade from "
        "start to end, dashed: buffer at the end)",
        fontsize=9,
    )
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def _pick_run(rows: list[EvaluationResult]) -> str | None:
    """Of the runs every method recorded, the one where the first method (in table order)
    has the most failed flights: a scenario where avoidance matters. Ties: the lowest."""
    from .report import _order

    rows = sorted(rows, key=lambda r: _order(r.method))
    runs = set.intersection(*(set(r.extra.get("trajectories", {})) for r in rows))
    if not runs:
        return None

    def failures(run: str) -> tuple:
        outcome = rows[0].extra["trajectories"][run]["outcome"]
        return (sum(o != 1 for o in outcome), -int(run))

    return max(runs, key=failures)


def draw_figures(
    results: list[EvaluationResult], out: Path, trajectory_preset: str | None = None
) -> list[tuple[str, Path]]:
    """Every figure the results allow; returns ``(caption, path)`` pairs."""
    from .report import _PAPER_PRESETS, _sweeps, family, method_label

    out.mkdir(parents=True, exist_ok=True)
    figs = []
    t2 = [r for r in results if r.preset in _PAPER_PRESETS and r.sigma == 0]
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
    for (method, setting), rows in _sweeps(results).items():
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
            return n_methods, _PAPER_PRESETS.get(p, 0)

        trajectory_preset = max(presets, key=score)
    if trajectory_preset is not None:
        rows = [r for r in results if r.preset == trajectory_preset and r.sigma == 0]
        run = _pick_run(rows) if rows else None
        if run is not None:
            title = f"Run {run} of {trajectory_preset}, seed {rows[0].seed}"
            p = plot_trajectories(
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

"""Learning curves of a training run (the paper's Figure 3): ``torchrl-maf plot-curves RUN_DIR``.

Two panels against training episodes: the mean episode reward per aircraft, and the total LOS
rate (aircraft + storm) of finished aircraft with the cost limit epsilon as a dashed line.
Raw per-iteration values are drawn faint, a moving average on top.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from torchrl_maf._text import ArgumentParser, plain
from torchrl_maf.training.logging import read_progress

__all__ = ["plot_curves", "main"]


def _smooth(y: np.ndarray, k: int) -> np.ndarray:
    ok = np.isfinite(y)
    if k <= 1 or ok.sum() < 2:
        return y
    yy = np.where(ok, y, 0.0)
    w = np.ones(k)
    num = np.convolve(yy, w, mode="full")[: len(y)]
    den = np.convolve(ok.astype(float), w, mode="full")[: len(y)]
    return np.where(den > 0, num / np.maximum(den, 1), np.nan)


#: printed under the curves: why training and evaluation differ
TRAINING_NOTE = (
    "training: flown with exploration noise (sigma annealed 1 -> 0.03) and, by default, "
    "without the filter's escape turn; evaluation: deterministic policy, full filter, fixed "
    "held-out scenarios"
)


def _label(run_dir: Path) -> str:
    cfg = run_dir / "config.yaml"
    if cfg.is_file():
        import yaml

        name = ((yaml.safe_load(cfg.read_text()) or {}).get("algorithm") or {}).get("name")
        if name:
            return str(name)
    return run_dir.name


def plot_curves(
    run_dir: str | Path | list,
    *,
    cost_limit: float = 0.01,
    out: str | Path | None = None,
    smooth: int = 10,
) -> Path:
    """Write ``learning_curves.png`` (and return its path) from ``run_dir/progress.csv``.

    ``run_dir`` may be a list of run folders: their curves are overlaid, labelled by
    algorithm, and ``out`` is then required.

    Example:
        >>> import tempfile
        >>> from torchrl_maf.training import RunLogger
        >>> d = tempfile.mkdtemp()
        >>> log = RunLogger(d, backend="none")
        >>> for i in range(3):
        ...     log.log({"episodes": 4 * i, "episode_reward": -i, "los": 0.1}, step=i)
        >>> plot_curves(d).name
        'learning_curves.png'
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not (isinstance(cost_limit, (int, float)) and math.isfinite(cost_limit)):
        raise ValueError(f"cost_limit={cost_limit!r} is invalid: expected a finite number")
    many = isinstance(run_dir, (list, tuple))
    dirs = [Path(d) for d in (run_dir if many else [run_dir])]
    if many and out is None:
        raise ValueError("plot_curves of several runs needs out=PATH")
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for j, d in enumerate(dirs):
        rows = read_progress(d)
        if not rows:
            raise ValueError(f"{str(d)!r}: progress.csv has no rows yet")

        def col(k, rows=rows):
            return np.array([r.get(k, math.nan) for r in rows], float)

        x = col("episodes")
        name = _label(d) + " " if many else ""
        c_train, c_eval = (f"C{j}", f"C{j}") if many else ("C0", "C1")
        for ax, key in ((axes[0], "episode_reward"), (axes[1], "los")):
            y = col(key)
            ax.plot(x, y, color=c_train, alpha=0.2, lw=0.8)
            ax.plot(x, _smooth(y, smooth), color=c_train, lw=1.8, label=f"{name}training")
            ev = col(f"eval_{key}")
            if np.isfinite(ev).any():
                m = np.isfinite(ev)
                ax.plot(x[m], ev[m], "o--", color=c_eval, ms=3, lw=1, label=f"{name}evaluation")
    for ax, label in ((axes[0], "episode reward (per aircraft)"), (axes[1], "total LOS rate")):
        ax.set_xlabel("training episodes")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[1].axhline(cost_limit, color="C3", ls="--", lw=1.2, label=f"epsilon = {cost_limit:g}")
    axes[1].set_ylim(bottom=0)
    for ax in axes:
        ax.legend(fontsize=7)
    # training LOS sits far above epsilon by design; say why on the figure, not only in docs
    fig.text(
        0.5,
        0.005,
        TRAINING_NOTE,
        ha="center",
        va="bottom",
        fontsize=7,
        color="0.35",
    )
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    out = Path(out) if out is not None else dirs[0] / "learning_curves.png"
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(
        prog="torchrl-maf plot-curves",
        description=plain(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "run_dir",
        nargs="+",
        help="run folder(s) of torchrl-maf train (with progress.csv); several "
        "are overlaid (then --out is required)",
    )
    parser.add_argument("--cost-limit", type=float, default=0.01, help="epsilon line (0.01)")
    parser.add_argument(
        "--out", default=None, help="output PNG (default RUN_DIR/learning_curves.png)"
    )
    parser.add_argument("--smooth", type=int, default=10, help="moving-average window (rows)")
    args = parser.parse_args(argv)
    try:
        dirs = args.run_dir if len(args.run_dir) > 1 else args.run_dir[0]
        path = plot_curves(dirs, cost_limit=args.cost_limit, out=args.out, smooth=args.smooth)
    except ValueError as err:
        print(f"torchrl-maf plot-curves: {err}", file=sys.stderr)
        return 2
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())

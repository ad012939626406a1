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
from torchrl_maf.evaluation.labels import method_label
from torchrl_maf.training.logging import read_progress

__all__ = ["main", "plot_curves", "run_label", "training_note"]


def _smooth(y: np.ndarray, k: int) -> np.ndarray:
    ok = np.isfinite(y)
    if k <= 1 or ok.sum() < 2:
        return y
    yy = np.where(ok, y, 0.0)
    w = np.ones(k)
    num = np.convolve(yy, w, mode="full")[: len(y)]
    den = np.convolve(ok.astype(float), w, mode="full")[: len(y)]
    return np.where(den > 0, num / np.maximum(den, 1), np.nan)


#: printed under the curves of a ``torchrl-maf train`` run without a config: why training
#: and evaluation differ
TRAINING_NOTE = (
    "training: flown with exploration noise (sigma annealed 1 -> 0.03) and, by default, "
    "without the filter's escape turn; evaluation: deterministic policy, full filter, fixed "
    "held-out scenarios"
)
_EVAL_NOTE = "evaluation: deterministic policy{filt}, fixed held-out scenarios"


def _config(run_dir: Path) -> dict:
    path = run_dir / "config.yaml"
    if not path.is_file():
        return {}
    import yaml

    return yaml.safe_load(path.read_text()) or {}


def _kind(cfg: dict) -> str:
    """Which recipe wrote a run's config: ``train``, ``mappo``, ``maddpg`` or ``""``."""
    if isinstance(cfg.get("algorithm"), dict):
        return "train"
    if "ppo" in cfg:
        return "mappo"
    if "ddpg" in cfg and "critic" in cfg:
        return "maddpg"
    return ""


def run_label(run_dir: str | Path) -> str:
    """The method name of a run folder: ``iddpg_maf``, ``iddpg_maf+projection`` (the filter
    when it is not the algorithm's default), ``mappo``, ``maddpg``, ...; else the folder's
    name."""
    run_dir = Path(run_dir)
    cfg = _config(run_dir)
    kind = _kind(cfg)
    if kind == "train" and cfg["algorithm"].get("name"):
        from torchrl_maf.training.checks import run_name

        return run_name(cfg)
    if kind == "mappo":
        name = str(cfg.get("variant") or "mappo") + ("_lag" if cfg.get("cost_critic") else "")
        return name + _filter_suffix(cfg)
    if kind == "maddpg":
        name = "maddpg" if cfg.get("critic") == "centralised" else "iddpg_torchrl"
        return name + _filter_suffix(cfg)
    return run_dir.name


def _filter_suffix(cfg: dict) -> str:
    """``+FILTER`` for a library baseline flown behind a filter (their default: none)."""
    f = str((cfg.get("filter") or {}).get("name", "identity"))
    return "" if f == "identity" else f"+{f}"


def training_note(run_dir: str | Path) -> str:
    """The caption under a run's curves, true to its algorithm: how training flew (noise and
    its annealing, or PPO's stochastic policy; the filter) against evaluation."""
    cfg = _config(Path(run_dir))
    kind = _kind(cfg)
    if kind == "train":
        s, f = cfg.get("schedule") or {}, (cfg.get("filter") or {}).get("name", "identity")
        noise = (
            f"exploration noise (sigma annealed {s['sigma_init']:g} -> {s['sigma_end']:g})"
            if "sigma_init" in s and "sigma_end" in s
            else "exploration noise"
        )
        if f == "identity":
            return f"training: flown with {noise}, no filter; " + _EVAL_NOTE.format(filt="")
        escape = "with" if cfg.get("train_escape") else "without"
        return (
            f"training: flown with {noise} behind the {f} filter, {escape} its escape turn; "
            + _EVAL_NOTE.format(filt=f", the full {f} filter")
        )
    f = str((cfg.get("filter") or {}).get("name", "identity"))
    behind = "no filter" if f == "identity" else f"behind the {f} filter"
    if kind == "mappo":
        loss = "a Lagrangian ClipPPOLoss with a cost critic" if cfg.get("cost_critic") else (
            "ClipPPOLoss")  # fmt: skip
        return (
            f"training: {str(cfg.get('variant', 'mappo')).upper()} (TorchRL {loss}, GAE), "
            f"flown with its stochastic policy (TanhNormal, learned scale), {behind}; "
            + _EVAL_NOTE.format(filt=" (tanh of the loc), " + behind)
        )
    if kind == "maddpg":
        d = cfg.get("ddpg") or {}
        return (
            "training: TorchRL DDPGLoss, flown with exploration noise (sigma annealed "
            f"{d.get('noise_init', 1.0):g} -> {d.get('noise_end', 0.03):g}), {behind}; "
            + _EVAL_NOTE.format(filt=", " + behind)
        )
    return TRAINING_NOTE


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
        _plot_run(axes, d, j, many=many, smooth=smooth)
    _label_axes(axes, cost_limit)
    # training LOS sits far above epsilon by design; say why on the figure, not only in docs
    notes = _add_notes(fig, dirs)
    if not many:
        fig.suptitle(method_label(run_label(dirs[0])), fontsize=9)
    fig.tight_layout(rect=(0, 0.035 * (1 + len(notes)), 1, 1))
    out = Path(out) if out is not None else dirs[0] / "learning_curves.png"
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def _plot_run(axes, d: Path, j: int, *, many: bool, smooth: int) -> None:
    """Draw run ``d`` (the ``j``-th) on the reward and LOS panels: raw training values faint,
    their moving average, and the periodic evaluations."""
    rows = read_progress(d)
    if not rows:
        raise ValueError(f"{str(d)!r}: progress.csv has no rows yet")

    def col(k):
        return np.array([r.get(k, math.nan) for r in rows], float)

    x = col("episodes")
    name = method_label(run_label(d)) + " " if many else ""
    c_train, c_eval = (f"C{j}", f"C{j}") if many else ("C0", "C1")
    for ax, key in ((axes[0], "episode_reward"), (axes[1], "los")):
        y = col(key)
        ax.plot(x, y, color=c_train, alpha=0.2, lw=0.8)
        ax.plot(x, _smooth(y, smooth), color=c_train, lw=1.8, label=f"{name}training")
        ev = col(f"eval_{key}")
        if np.isfinite(ev).any():
            m = np.isfinite(ev)
            ax.plot(x[m], ev[m], "o--", color=c_eval, ms=3, lw=1, label=f"{name}evaluation")


def _label_axes(axes, cost_limit: float) -> None:
    """The panels' labels, grids and legends, and the epsilon line on the LOS panel."""
    for ax, label in ((axes[0], "episode reward (per aircraft)"), (axes[1], "total LOS rate")):
        ax.set_xlabel("training episodes")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[1].axhline(cost_limit, color="C3", ls="--", lw=1.2, label=f"epsilon = {cost_limit:g}")
    axes[1].set_ylim(bottom=0)
    for ax in axes:
        ax.legend(fontsize=7)


def _add_notes(fig, dirs: list[Path]) -> list[str]:
    """Write each recipe's training note once under the panels; returns the lines written."""
    import textwrap

    notes = list(dict.fromkeys(training_note(d) for d in dirs))  # each recipe's once
    notes = [line for n in notes for line in textwrap.wrap(n, 150)]
    fig.text(
        0.5,
        0.005,
        "\n".join(notes),
        ha="center",
        va="bottom",
        fontsize=7,
        color="0.35",
    )
    return notes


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

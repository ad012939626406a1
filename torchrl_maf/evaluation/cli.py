"""torchrl-maf evaluate: score methods over presets and noise levels, one JSON each.

Example::

    torchrl-maf evaluate --methods straight,mvp,fmt --presets paper-n4,paper-n6,paper-n8 \\
        --runs 100 --out results/baselines --workers 2

Every mistake in the arguments (an unknown method, preset or policy, a missing or broken
scenario file, a count below 1) is one line on stderr and exit status 2, before any run; so
is a request this machine cannot hold (the memory estimate of ``plan_evaluation`` over what
is available) or whose result file ``report`` would refuse to read (over
``MAX_RESULT_BYTES``). Runs are flown in chunks (``--max-batch``, by default the runs whose
estimated memory fits 512 MiB), so memory does not grow with ``--runs``.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from storm_airspace import PRESETS, parse_overrides, preset_config

from torchrl_maf._text import ArgumentParser, plain

__all__ = ["DEFAULT_PRESETS", "DEFAULT_SEED", "RESERVED_SEEDS", "main", "result_filename"]

#: the default seed of the scenario draws: held out, i.e. none of :data:`RESERVED_SEEDS`
DEFAULT_SEED = 4242
#: seeds the project's training already used: ``torchrl-maf train``'s ``seed`` (0), its
#: periodic and final evaluations' ``eval.seed`` (1000, on which the shipped policies were
#: tuned) and the seed looked at while tuning them (2026)
RESERVED_SEEDS = {
    0: "the training seed",
    1000: "the periodic-evaluation seed",
    2026: "looked at while tuning",
}
#: the default settings: the paper's Table 2
DEFAULT_PRESETS = "paper-n4,paper-n6,paper-n8"
DEFAULT_METHODS = "straight,mvp,fmt"


def result_filename(method: str, setting: str, sigma: float) -> str:
    """The JSON name of one (method, preset or scenario, sigma) result."""
    safe = lambda s: re.sub(r"[^A-Za-z0-9_.-]+", "-", s).strip("-")  # noqa: E731
    return f"{safe(method)}__{safe(setting)}__sigma{sigma:g}.json"


def _list(text: str, what: str) -> list[str]:
    items = [x.strip() for x in text.split(",") if x.strip()]
    if not items:
        raise ValueError(f"--{what}: expected a comma-separated list, got {text!r}")
    return items


def _count(value, what: str, *, lo: int) -> int:
    try:
        v = int(value)
    except (TypeError, ValueError):
        raise ValueError(f"--{what}={value!r} is invalid: expected an integer >= {lo}") from None
    if v < lo:
        raise ValueError(f"--{what}={value!r} is invalid: expected an integer >= {lo}")
    return v


def _runs(text: str) -> int:
    """``--runs``: an integer, also written ``1e6`` or ``1_000_000`` (a whole number only)."""
    try:
        return int(text)
    except ValueError:
        pass
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"--runs={text!r} is invalid: expected an integer >= 1") from None
    if not (v.is_integer() and v >= 1):  # inf and nan are not integers either
        raise ValueError(f"--runs={text!r} is invalid: expected an integer >= 1")
    return int(v)


def _check_size(kind: str, name: str, args, overrides: dict, record: tuple, workers: int) -> None:
    """Refuse, before any run, a setting this machine cannot hold or whose result file the
    package would not read back (one line each: the estimate and the limit)."""
    from .protocol import MAX_RESULT_BYTES, plan_evaluation, result_file_bytes

    try:
        plan = plan_evaluation(
            preset=name if kind == "preset" else None,
            scenario=args.scenario if kind == "scenario" else None,
            config=overrides or None,
            n_runs=args.runs,
            max_batch=args.max_batch,
            workers=workers,
        )
    except ValueError as err:  # the command's own prefix replaces the library's
        raise ValueError(f"{name}: {str(err).removeprefix('evaluate: ')}") from None
    cfg = plan.config
    recorded = sum(1 for r in set(record) if r < args.runs)
    size = result_file_bytes(
        args.runs, cfg.n_aircraft, recorded=recorded, steps=cfg.episode_steps + 1
    )
    if size > MAX_RESULT_BYTES:
        per_run = cfg.n_aircraft + 7
        most = max((MAX_RESULT_BYTES - (size - args.runs * per_run)) // per_run, 0)
        raise ValueError(
            f"{name}: the result file of --runs {args.runs} would be about "
            f"{size / 2**20:.0f} MiB ({per_run} bytes a run for the per-run outcomes), over "
            f"the {MAX_RESULT_BYTES // 2**20} MiB that EvaluationResult.load and report read; "
            f"fly at most about {most} runs per file"
        )


def _sigma(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"--sigma: {text!r} is not a number") from None
    if not (0.0 <= v < float("inf")):
        raise ValueError(f"--sigma: {text!r} is invalid: expected a finite number >= 0")
    return v


def _check_scenario(path: str) -> None:
    """Read the scenario file once up front, so a missing or broken one fails before any run."""
    from storm_airspace import load_scenario

    if not Path(path).is_file():
        raise ValueError(f"--scenario {path!r}: no such file")
    try:
        load_scenario(path)
    except (ValueError, TypeError, KeyError, OSError) as err:
        msg = str(err) if str(path) in str(err) else f"{path}: {err}"
        raise ValueError(" ".join(f"--scenario {msg}".split())) from None  # one line


def _parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="torchrl-maf evaluate", description=plain(__doc__, first_line=True))
    _add_flown(p)
    _add_runs(p)
    _add_execution(p)
    _add_results(p)
    return p


def _add_flown(p: argparse.ArgumentParser) -> None:
    """What is flown: the methods, and the presets or scenario file at the noise levels."""
    p.add_argument(
        "--methods",
        default=DEFAULT_METHODS,
        help=f"comma-separated (default {DEFAULT_METHODS}): straight, mvp, fmt, safe-bin, "
        "registered names, NAME+FILTER (a method behind a filter), or policy:X for a learned "
        "policy: X a shipped policy's name, a policy file, a run folder holding policy.pt, "
        "or a bare name for the newest run runs/X/<stamp>/policy.pt of the working "
        "directory (a shipped name wins; pass the run folder to pick a run)",
    )
    p.add_argument(
        "--presets",
        default=DEFAULT_PRESETS,
        help=f"comma-separated presets (default {DEFAULT_PRESETS}, the paper's Table 2), "
        f"from {sorted(PRESETS)}",
    )
    p.add_argument(
        "--scenario",
        default=None,
        help="a scenario file (YAML/JSON) to replay instead of the presets (default: none)",
    )
    p.add_argument(
        "--sigma",
        default=None,
        help="comma-separated position-noise levels (default: the preset's, 0)",
    )


def _add_runs(p: argparse.ArgumentParser) -> None:
    """The runs: how many, the seed of their scenarios, how many side by side."""
    p.add_argument(
        "--runs",
        default="100",
        help="scenarios per method and setting (default 100; 1e6 is read as 1000000)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=DEFAULT_SEED,
        help="seed of the scenario draws: the same seed flies every method on the same "
        f"scenarios (default {DEFAULT_SEED}, held out: not train's seed 0, not its "
        "evaluation seed eval.seed=1000, on which runs are scored, the best policy kept and "
        "the shipped policies tuned, not 2026, already looked at while tuning them)",
    )
    p.add_argument(
        "--max-batch",
        type=int,
        default=None,
        help="runs side by side at most, the chunk size (default: the runs whose estimated "
        "memory fits 512 MiB, 4596 of paper-n8, 476 of scale-600, and at most runs / "
        "workers); at sigma > 0 the chunk size decides the noise a run sees",
    )


def _add_execution(p: argparse.ArgumentParser) -> None:
    """How the runs are flown: the progress bar, the worker processes, the policies' device."""
    p.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="a progress bar of the runs on stderr (default: on when stderr is a terminal)",
    )
    p.add_argument(
        "--workers",
        default="1",
        help="processes that fly the chunks (default 1); the results are those of one "
        "process for the same seed and chunk size, only the timing differs",
    )
    p.add_argument(
        "--device",
        default="cpu",
        help="where learned policies (policy:NAME) fly: cpu, cuda, cuda:N or auto (default "
        "cpu); the env's outputs move there once per step; the other methods fly on the CPU",
    )


def _add_results(p: argparse.ArgumentParser) -> None:
    """What the results are and where they go: the folder, the config fields set on every
    setting, the runs whose trajectories are kept."""
    p.add_argument(
        "--out",
        default="results/evaluate",
        help="directory of the result JSONs (default results/evaluate; created if missing)",
    )
    p.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="FIELD=VALUE",
        help="AirspaceConfig fields on top of each preset or scenario (default: none), e.g. "
        "storm_test=circle route_length_frac=0.3,0.5 (a scenario file is flown with the "
        "AirspaceConfig defaults otherwise: the ellipse storm test)",
    )
    p.add_argument(
        "--record-runs",
        default="0",
        help="comma-separated runs whose trajectories are kept (default 0; '' for none)",
    )


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    import torch

    from torchrl_maf.policies import resolve_device

    from .methods import resolve_method
    from .protocol import evaluate

    torch.set_num_threads(1)  # small policies; the simulator dominates
    try:
        methods = _list(args.methods, "methods")
        factories = {m: resolve_method(m) for m in methods}
        if args.scenario is not None:
            settings = [("scenario", Path(args.scenario).stem)]
        else:
            settings = []
            for p in _list(args.presets, "presets"):
                if p not in PRESETS:
                    raise ValueError(f"unknown preset {p!r}; allowed: {sorted(PRESETS)}")
                settings.append(("preset", p))
        sigmas = [None] if args.sigma is None else [_sigma(s) for s in _list(args.sigma, "sigma")]
        record = tuple(
            _count(x, "record-runs", lo=0) for x in args.record_runs.split(",") if x.strip()
        )
        args.runs = _count(_runs(args.runs), "runs", lo=1)
        if args.max_batch is not None:
            _count(args.max_batch, "max-batch", lo=1)
        workers = _count(args.workers, "workers", lo=1)
        device = resolve_device(args.device, key="--device")
        if device.type != "cpu" and workers > 1:
            raise ValueError(
                f"--device {args.device} with --workers {workers}: worker processes fly on "
                "the CPU only; use --workers 1 or --device cpu"
            )
        if args.scenario is not None:
            _check_scenario(args.scenario)
        overrides = parse_overrides(args.set)
        for kind, name in settings:  # every setting must take the overrides, before any run
            if kind == "preset":
                preset_config(name, **overrides)
        for kind, name in settings:  # and fit this machine and the result-file limit
            _check_size(kind, name, args, overrides, record, workers)
    except (ValueError, OSError) as err:
        print(f"torchrl-maf evaluate: {err}", file=sys.stderr)
        return 2
    out = Path(args.out)
    progress = sys.stderr.isatty() if args.progress is None else args.progress
    for kind, name in settings:
        for sigma in sigmas:
            for m in methods:
                try:
                    res = evaluate(
                        factories[m],
                        preset=name if kind == "preset" else None,
                        scenario=args.scenario if kind == "scenario" else None,
                        config=overrides or None,
                        n_runs=args.runs,
                        seed=args.seed,
                        sigma=sigma,
                        max_batch=args.max_batch,
                        method=m,
                        record_runs=record,
                        workers=workers,
                        progress=progress,
                        device=device if m.startswith("policy:") else "cpu",
                    )
                except ValueError as err:  # e.g. an unknown policy:NAME, a bad scenario file
                    print(f"torchrl-maf evaluate: {m} on {name}: {err}", file=sys.stderr)
                    return 2
                path = res.save(out / result_filename(m, name, res.sigma))
                print(f"{res.summary()}  [{res.timing['wall_s']:.1f} s] -> {path}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Run logging: ``progress.csv`` (the figures' source) plus a TorchRL logger (CSV or wandb)."""

from __future__ import annotations

import contextlib
import csv
import importlib
import io
import logging
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from torchrl_maf._io import WriteError

from .checkpoint import write_text_atomic

__all__ = [
    "RunLogger",
    "LOGGER_BACKENDS",
    "check_logger_backend",
    "evaluate_command",
    "evaluation_table",
    "read_progress",
    "quiet_storage_init",
]

LOGGER_BACKENDS = ("csv", "wandb", "none")
#: backend -> (the module it needs, the extra that installs it)
_BACKEND_NEEDS = {"wandb": ("wandb", "wandb")}


def check_logger_backend(backend: str, *, key: str = "logger.backend") -> None:
    """A one-line ValueError for a backend that is unknown or whose module is not installed,
    so a recipe refuses it before it makes any run folder.

    Example:
        >>> check_logger_backend("csv")
        >>> check_logger_backend("tensorboard")
        Traceback (most recent call last):
        ...
        ValueError: logger.backend='tensorboard' is invalid; allowed: ['csv', 'wandb', 'none']
    """
    if backend not in LOGGER_BACKENDS:
        raise ValueError(f"{key}={backend!r} is invalid; allowed: {list(LOGGER_BACKENDS)}")
    if backend in _BACKEND_NEEDS:
        module, extra = _BACKEND_NEEDS[backend]
        try:
            importlib.import_module(module)
        except ImportError:
            raise ValueError(
                f"{key}={backend!r} needs the {module!r} package, which is not installed "
                f"(pip install -e '.[{extra}]', or logger.backend=csv)"
            ) from None


class RunLogger:
    """One row per training iteration to ``run_dir/progress.csv`` and to a TorchRL logger.

    Args:
        run_dir: the run folder.
        backend: ``"csv"`` (TorchRL CSVLogger under ``run_dir/logs``), ``"wandb"`` (TorchRL
            WandbLogger; offline unless ``wandb_mode`` says otherwise) or ``"none"``
            (``progress.csv`` only).
        exp_name: experiment name for the TorchRL logger.
        project: wandb project.
        wandb_mode: ``"offline"`` (default: nothing leaves the machine), ``"online"`` or
            ``"disabled"``.
        resume_step: continue a run from its checkpoint at this step: what was logged after
            it (``progress.csv`` rows with a larger ``iteration``, the CSV logger's scalars
            with a larger step) is dropped first, so that each step appears once when the
            resumed run logs it again. wandb keeps its own history (a resumed run is a new
            wandb run in the same folder).

    Example:
        >>> import tempfile
        >>> d = tempfile.mkdtemp()
        >>> log = RunLogger(d, backend="none")
        >>> log.log({"iteration": 1, "episode_reward": -3.0}, step=1)
        >>> read_progress(d)[0]["episode_reward"]
        -3.0
    """

    def __init__(
        self,
        run_dir: str | Path,
        *,
        backend: str = "csv",
        exp_name: str = "train",
        project: str = "torchrl-maf",
        wandb_mode: str = "offline",
        resume_step: int | None = None,
    ) -> None:
        if backend not in LOGGER_BACKENDS:
            raise ValueError(f"logger={backend!r} is invalid; allowed: {list(LOGGER_BACKENDS)}")
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.run_dir / "progress.csv"
        self._fields: list[str] | None = None
        if resume_step is not None:
            self._truncate(int(resume_step), self.run_dir / "logs" / exp_name / "scalars")
        if self.path.exists():  # resumed run: keep appending with the same columns
            with self.path.open() as f:
                self._fields = next(csv.reader(f), None)
        self.logger = None
        if backend == "csv":
            from torchrl.record.loggers import CSVLogger

            self.logger = CSVLogger(exp_name=exp_name, log_dir=str(self.run_dir / "logs"))
        elif backend == "wandb":
            from torchrl.record.loggers import WandbLogger

            if wandb_mode not in ("offline", "online", "disabled"):
                raise ValueError(
                    f"logger.wandb_mode={wandb_mode!r} is invalid; allowed: "
                    "['offline', 'online', 'disabled']"
                )
            self.logger = WandbLogger(
                exp_name=exp_name,
                save_dir=str(self.run_dir),
                project=project,
                offline=wandb_mode == "offline",
                mode=wandb_mode,
            )

    def _truncate(self, step: int, scalars: Path) -> None:
        """Drop what was logged after ``step`` (and any row a kill left half-written)."""
        if self.path.exists():
            with self.path.open(newline="") as f:
                rows = list(csv.reader(f))
            if rows:
                header, body = rows[0], rows[1:]
                col = header.index("iteration") if "iteration" in header else None
                keep = []
                for i, r in enumerate(body):
                    if len(r) != len(header):
                        continue
                    at = _number(r[col]) if col is not None else i + 1  # one row per step
                    if at is not None and at <= step:
                        keep.append(r)
                if len(keep) != len(body):
                    buf = io.StringIO()
                    csv.writer(buf).writerows([header, *keep])
                    write_text_atomic(self.path, buf.getvalue())
        for path in sorted(scalars.glob("*.csv")) if scalars.is_dir() else ():
            lines = path.read_text().splitlines()
            keep = [ln for ln in lines if _step_of(ln) is not None and _step_of(ln) <= step]
            if len(keep) != len(lines):
                write_text_atomic(path, "".join(ln + "\n" for ln in keep))

    def _append(self, values: list) -> None:
        """One row at the end of progress.csv; a write the OS refuses (a full disk) leaves the
        file as it was and raises a one-line :class:`~torchrl_maf._io.WriteError`."""
        buf = io.StringIO()
        csv.writer(buf).writerow(values)
        size = self.path.stat().st_size
        try:
            with self.path.open("a", newline="") as f:
                f.write(buf.getvalue())
        except OSError as err:
            with contextlib.suppress(OSError):
                os.truncate(self.path, size)  # no half row
            raise WriteError(self.path, err) from None

    def log(self, row: dict[str, Any], step: int) -> None:
        new = [k for k in row if k not in (self._fields or [])]
        if self._fields is None:
            self._fields = list(row)
            with self.path.open("w", newline="") as f:
                csv.writer(f).writerow(self._fields)
        elif new:  # a column appears later (evaluation rows): rewrite with the wider header
            with self.path.open() as f:
                old = list(csv.DictReader(f))
            self._fields += new
            buf = io.StringIO()
            w = csv.DictWriter(buf, fieldnames=self._fields, restval="")
            w.writeheader()
            w.writerows(old)
            write_text_atomic(self.path, buf.getvalue())  # a kill here keeps the old file
        self._append([row.get(k, "") for k in self._fields])
        if self.logger is not None:
            for k, v in row.items():
                if isinstance(v, (int, float)) and not (isinstance(v, float) and math.isnan(v)):
                    self.logger.log_scalar(k, v, step=step)


def _number(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def _step_of(line: str) -> float | None:
    """The step of a TorchRL CSVLogger scalar line ``step,value`` (None: not one)."""
    step, sep, value = line.partition(",")
    if not sep or _number(value) is None:
        return None
    return _number(step)


def read_progress(run_dir: str | Path) -> list[dict[str, float]]:
    """The rows of ``run_dir/progress.csv`` as floats (empty cells become NaN)."""
    path = Path(run_dir) / "progress.csv"
    if not path.is_file():
        raise ValueError(
            f"{str(path)!r} does not exist: expected a run folder of torchrl-maf train"
        )
    rows = []
    with path.open() as f:
        for r in csv.DictReader(f):
            rows.append({k: float(v) if v not in ("", None) else math.nan for k, v in r.items()})
    return rows


class _DropStorageInit(logging.Filter):
    """TorchRL logs ``Initialized LazyTensorStorage`` (INFO) on the first buffer write, which
    breaks the progress bar: drop that line only, every other record passes."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not (
            record.levelno == logging.INFO
            and record.getMessage().startswith("Initialized LazyTensorStorage")
        )


@contextlib.contextmanager
def quiet_storage_init():
    """Within the block TorchRL's ``Initialized LazyTensorStorage`` line is not logged."""
    log, drop = logging.getLogger("torchrl"), _DropStorageInit()
    log.addFilter(drop)
    try:
        yield
    finally:
        log.removeFilter(drop)


def _cell(r: Mapping[str, float] | None) -> str:
    if not r:
        return "—"
    return f"{100 * r['rate']:.1f} [{100 * r['ci_low']:.1f}, {100 * r['ci_high']:.1f}]"


def evaluation_table(res, *, method: str | None = None, indent: str = "  ") -> str:
    """A small table of an evaluation result (:class:`~torchrl_maf.evaluation.EvaluationResult`):
    the method, sigma, goal reach / aircraft LOS / storm LOS in % with 95 % Wilson intervals,
    per aircraft-run and per episode; what ``torchrl-maf train`` ends with.

    Example:
        >>> from torchrl_maf.evaluation import evaluate
        >>> from torchrl_maf.evaluation.methods import resolve_method
        >>> res = evaluate(resolve_method("straight"), preset="paper-n4", n_runs=2, seed=3)
        >>> print(evaluation_table(res).splitlines()[0].split())
        ['method', 'sigma', 'per', 'goal', 'reach', '%', 'aircraft', 'LOS', '%', 'storm', 'LOS', '%']
    """
    name = method or res.method
    r, e = res.rates, res.episode_rates or {}
    rows = [
        ("method", "sigma", "per", "goal reach %", "aircraft LOS %", "storm LOS %"),
        (name, f"{res.sigma:g}", "aircraft-run", _cell(r["reached"]),
         _cell(r["aircraft_los"]), _cell(r["storm_los"])),
        (name, f"{res.sigma:g}", "episode", _cell(e.get("all_reached")),
         _cell(e.get("any_aircraft_los")), _cell(e.get("any_storm_los"))),
    ]  # fmt: skip
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = [
        indent + "  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip()
        for row in rows
    ]
    n = sum(res.counts.values())
    d = res.distance_ratio or {}
    ratio = f"; distance ratio {d['mean']:.2f} +- {d['sd']:.2f}" if d.get("n") else ""
    lines += [
        f"{indent}per episode: every aircraft reached / any aircraft LOS / any storm LOS;",
        f"{indent}left the airspace {res.counts['left_airspace']}, timeout "
        f"{res.counts['timeout']} of {n} aircraft-runs{ratio}",
    ]
    return "\n".join(lines)


def evaluate_command(
    run_dir: str | Path,
    *,
    preset: str,
    overrides: Mapping[str, Any] | None = None,
    runs: int = 100,
) -> str:
    """The ``torchrl-maf evaluate`` command that scores a run's ``policy.pt`` again, on the
    run's setting (``preset`` plus the AirspaceConfig ``overrides`` it trained with) and on
    the held-out default seed.

    Example:
        >>> evaluate_command("runs/iddpg/20260101-120000", preset="paper-n4",
        ...                  overrides={"n_aircraft": 3}, runs=50)
        'torchrl-maf evaluate --methods policy:runs/iddpg/20260101-120000 --presets paper-n4 --runs 50 --set n_aircraft=3'
    """
    import shlex

    parts = ["torchrl-maf", "evaluate", "--methods", f"policy:{Path(run_dir).as_posix()}"]
    parts += ["--presets", str(preset), "--runs", str(int(runs))]
    sets = []
    for k, v in (overrides or {}).items():
        if isinstance(v, (list, tuple)):
            v = ",".join(str(x) for x in v)
        elif isinstance(v, bool):
            v = str(v).lower()
        elif v is None:
            v = "none"
        sets.append(f"{k}={v}")
    if sets:
        parts += ["--set", *sets]
    return " ".join(shlex.quote(p) for p in parts)

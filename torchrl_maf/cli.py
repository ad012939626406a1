"""The ``torchrl-maf`` command: one entry point, one subcommand per job.

Each subcommand lives in its own module as ``main(argv: list[str]) -> int``; this file only
dispatches, so adding a job never touches the others. Hydra recipes (``train``,
``pretrain-filter``) take hydra overrides, e.g. ``torchrl-maf train algorithm=iddpg``.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable
from typing import Any

#: subcommand -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("torchrl_maf.demo", "roll out a scripted policy, print metrics, write the figure"),
    "bench": ("torchrl_maf.bench", "benchmarks: env, filter, train, eval"),
    "pretrain-filter": ("torchrl_maf_recipes.pretrain_filter", "pre-train MAF-Net (hydra)"),
    "train": ("torchrl_maf_recipes.train", "train IDDPG-MAF and baselines (hydra)"),
    "train-mappo": ("torchrl_maf_recipes.mappo", "TorchRL's MAPPO / IPPO on the same env (hydra)"),
    "train-maddpg": ("torchrl_maf_recipes.maddpg", "TorchRL's MADDPG on the same env (hydra)"),
    "evaluate": ("torchrl_maf.evaluation.cli", "score methods with the evaluation protocol"),
    "report": ("torchrl_maf.evaluation.report", "tables and figures from result JSONs"),
    "plot-curves": ("torchrl_maf.plotting", "learning curves of a training run"),
}


def _usage() -> str:
    lines = ["usage: torchrl-maf <command> [args]", "", "commands:"]
    lines += [f"  {name:<16} {help_}" for name, (_, help_) in SUBCOMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        print(f"torchrl-maf: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(SUBCOMMANDS[name][0])
    rc = module.main(rest)
    return int(rc or 0)


def run_hydra(
    hydra_main,
    prog: str,
    argv: list[str] | None = None,
    *,
    config_dir: str | None = None,
    config_name: str | None = None,
    open_keys: tuple[str, ...] = (),
    check: Callable[[Any], None] | None = None,
) -> int:
    """Run a ``@hydra.main`` function with ``argv`` as its overrides, returning a status.

    Hydra reads ``sys.argv`` and exits on bad overrides; recipes' ``main(argv)`` call this so
    that ``torchrl-maf <recipe> key=value`` and tests get a return code instead.

    With ``config_dir`` and ``config_name``, the overrides are first composed without running
    anything, so every mistake in them costs one line on stderr and exit status 2 before any
    work: a key hydra cannot compose, a key added with ``+key=`` that the recipe's config does
    not have (allowed only under ``open_keys``, whose values the recipe validates itself), and
    whatever ``check(cfg)`` rejects with a ``ValueError``. Arguments that start with ``-``
    (``--help``, ``--cfg job``, ``-m``) go to hydra untouched.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if config_dir is not None and not any(a.startswith("-") for a in argv):
        try:
            cfg = _compose(config_dir, config_name, argv, open_keys=open_keys)
            if check is not None:
                check(cfg)
        except ValueError as err:
            print(f"{prog}: {err}", file=sys.stderr)
            return 2
    old = sys.argv
    sys.argv = [prog, *argv]
    try:
        hydra_main()
    except SystemExit as stop:
        return int(stop.code or 0)
    finally:
        sys.argv = old
    return 0


def _compose(config_dir: str, config_name: str, overrides: list[str], *, open_keys=()):
    """The composed config of ``overrides``; a one-line ValueError for anything wrong in them."""
    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf import OmegaConf

    with initialize_config_dir(config_dir=config_dir, version_base=None):
        try:
            cfg = compose(config_name, overrides=overrides)
        except HydraException as err:
            raise ValueError(_one_line_hydra_error(err, compose(config_name))) from None
        # what the same command composes without its additions: the keys the recipe knows
        known = compose(config_name, overrides=[o for o in overrides if not o.startswith("+")])
    have, ref = _leaf_paths(OmegaConf.to_container(cfg)), _leaf_paths(OmegaConf.to_container(known))
    added = [
        p for p in sorted(have - ref) if not any(p == k or p.startswith(k + ".") for k in open_keys)
    ]
    if added:
        parent = added[0].rpartition(".")[0]
        node = OmegaConf.select(known, parent) if parent else known
        allowed = sorted(node.keys()) if hasattr(node, "keys") else []
        where = f"under {parent!r}" if parent else "at the top level"
        raise ValueError(
            f"unknown config key(s) {added} (added with '+'): this recipe does not read them; "
            f"keys {where}: {allowed}"
            + (f"; free-form keys only under {list(open_keys)}" if open_keys else "")
        )
    return cfg


def _leaf_paths(node, prefix: str = "") -> set[str]:
    if isinstance(node, dict) and node:
        out = set()
        for k, v in node.items():
            out |= _leaf_paths(v, f"{prefix}.{k}" if prefix else str(k))
        return out
    return {prefix} if prefix else set()


def _one_line_hydra_error(err: Exception, default_cfg) -> str:
    """Hydra's multi-line composition errors, as one line that says what is allowed."""
    import re

    text = str(err)
    m = re.search(r"Could not override '([^']+)'", text)
    if m:
        from omegaconf import OmegaConf

        key = m.group(1)
        parent = key.rpartition(".")[0]
        node = OmegaConf.select(default_cfg, parent) if parent else default_cfg
        if hasattr(node, "keys"):
            where = f"under {parent!r}" if parent else "at the top level"
            return f"unknown config key {key!r}; keys {where}: {sorted(node.keys())}"
    keep = []
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith(("To append", "Config search path", "provider=")):
            continue
        keep.append(line)
    return re.sub(r"\s*Available options in", "; available options in", " ".join(keep))


if __name__ == "__main__":
    sys.exit(main())

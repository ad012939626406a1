"""The ``torchrl-maf`` command: one entry point, one subcommand per job.

Each subcommand lives in its own module as ``main(argv: list[str]) -> int``; this file only
dispatches, so adding a job never touches the others. Hydra recipes (``train``,
``pretrain-filter``) take hydra overrides, e.g. ``torchrl-maf train algorithm=iddpg``.

This module is the top layer: it names the recipes (``torchrl_maf_recipes``) by string and
imports one only to run it; nothing in the package imports this module.
"""

from __future__ import annotations

import importlib
import sys

#: subcommand -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("torchrl_maf.demo", "roll out a scripted policy, print metrics, write the figure"),
    "bench": ("torchrl_maf.bench", "speed benchmarks: env, filter, train, eval, sim"),
    "pretrain-filter": ("torchrl_maf_recipes.pretrain_filter", "pre-train MAF-Net (hydra)"),
    "train": ("torchrl_maf_recipes.train", "train IDDPG-MAF and baselines (hydra)"),
    "train-mappo": ("torchrl_maf_recipes.mappo", "TorchRL's MAPPO / IPPO on the same env (hydra)"),
    "train-maddpg": ("torchrl_maf_recipes.maddpg", "TorchRL's MADDPG on the same env (hydra)"),
    "evaluate": ("torchrl_maf.evaluation.cli", "score methods with the evaluation protocol"),
    "report": ("torchrl_maf.evaluation.report", "tables and figures from result JSONs"),
    "plot-curves": ("torchrl_maf.plotting", "learning curves of a training run"),
    "export-bluesky": ("torchrl_maf.bluesky_export", "preset scenarios as BlueSky .scn"),
    "import-bluesky": ("torchrl_maf.bluesky_import", "a BlueSky .scn as a scenario file"),
    "fly-bluesky": ("torchrl_maf.bluesky_fly", "fly methods in BlueSky beside our simulator"),
}


def _usage() -> str:
    lines = ["usage: torchrl-maf <command> [args]  |  torchrl-maf --version", "", "commands:"]
    lines += [f"  {name:<16} {help_}" for name, (_, help_) in SUBCOMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if argv[0] in ("--version", "-V"):
        from torchrl_maf._version import __version__

        print(f"torchrl-maf {__version__}")
        return 0
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        print(f"torchrl-maf: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(SUBCOMMANDS[name][0])
    rc = module.main(rest)
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())

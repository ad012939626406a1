"""The ``torchrl-maf`` command: one entry point, one subcommand per job.

Each subcommand lives in its own module as ``main(argv: list[str]) -> int``; this file only
dispatches, so adding a job never touches the others. Hydra recipes (``train``,
``pretrain-filter``) take hydra overrides, e.g. ``torchrl-maf train algorithm=iddpg``.

This module is the top layer: it names the recipes (``torchrl_maf_recipes``) by string and
imports one only to run it; nothing in the package imports this module.

**A user's own parts by name.** Filters, algorithms and methods are registered in the running
process (docs/architecture.md, "Where a new part goes"). ``--import MODULE`` before the
command (repeatable) imports a module that registers them, so everything it trained evaluates
and reports from the CLI: ``torchrl-maf --import my_parts evaluate --methods policy:RUN``
(the current folder is searched first, as ``python -m`` does). An installed package can do the
same for every command with an entry point in the ``torchrl_maf.plugins`` group.
"""

from __future__ import annotations

import importlib
import sys

#: subcommand -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("torchrl_maf.demo", "roll out a scripted policy, print metrics, write the figure"),
    "bench": ("torchrl_maf.bench", "speed benchmarks: env, filter, train, eval, sim, ttq"),
    "pretrain-filter": ("torchrl_maf_recipes.pretrain_filter", "pre-train MAF-Net (hydra)"),
    "train": ("torchrl_maf_recipes.train", "train IDDPG-MAF and baselines (hydra)"),
    "train-mappo": ("torchrl_maf_recipes.mappo", "TorchRL's MAPPO / IPPO on the same env (hydra)"),
    "train-maddpg": ("torchrl_maf_recipes.maddpg", "TorchRL's MADDPG on the same env (hydra)"),
    "evaluate": ("torchrl_maf.evaluation.cli", "score methods with the evaluation protocol"),
    "report": ("torchrl_maf.evaluation.report", "tables and figures from result JSONs"),
    "plot-curves": ("torchrl_maf.plotting", "learning curves of a training run"),
    "export-bluesky": ("torchrl_maf.bluesky.export", "preset scenarios as BlueSky .scn"),
    "import-bluesky": ("torchrl_maf.bluesky.import_", "a BlueSky .scn as a scenario file"),
    "fly-bluesky": ("torchrl_maf.bluesky.fly", "fly methods in BlueSky beside our simulator"),
}


#: entry-point group whose modules every command imports first (a package's own parts)
PLUGIN_GROUP = "torchrl_maf.plugins"


def _usage() -> str:
    lines = [
        "usage: torchrl-maf [--import MODULE ...] <command> [args]  |  torchrl-maf --version",
        "",
        "  --import MODULE  import MODULE first (it registers filters, algorithms, methods)",
        "",
        "commands:",
    ]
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
    try:
        argv = _imports(argv)
    except ValueError as err:
        print(f"torchrl-maf: {err}", file=sys.stderr)
        return 2
    if not argv:
        print(f"torchrl-maf: no command after --import\n\n{_usage()}", file=sys.stderr)
        return 2
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        print(f"torchrl-maf: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    try:
        module = importlib.import_module(SUBCOMMANDS[name][0])
        rc = module.main(rest)
    except KeyboardInterrupt:  # Ctrl-C in any command: one line, the shell's status
        print(f"torchrl-maf {name}: interrupted", file=sys.stderr)
        return 130
    except OSError as err:  # what the OS refused: a full disk (torchrl_maf._io.WriteError), ...
        print(f"torchrl-maf {name}: {err}", file=sys.stderr)
        return 1
    return int(rc or 0)


def _import(module: str, what: str) -> None:
    try:
        importlib.import_module(module)
    except Exception as err:  # noqa: BLE001 - any failure of a user's module: one line
        text = str(err).splitlines()[0] if str(err) else ""
        raise ValueError(f"{what} {module!r} failed: {type(err).__name__}: {text}") from None


def _imports(argv: list[str]) -> list[str]:
    """Import the ``--import MODULE`` modules before the command and the plugins' entry
    points; the rest of ``argv``."""
    from importlib.metadata import entry_points

    for ep in entry_points(group=PLUGIN_GROUP):
        _import(ep.value.split(":")[0], f"plugin {ep.name!r}: import of")
    while argv and (argv[0] == "--import" or argv[0].startswith("--import=")):
        if argv[0] == "--import":
            if len(argv) < 2 or not argv[1] or argv[1].startswith("-"):
                raise ValueError("--import needs a module name, e.g. --import my_parts")
            module, argv = argv[1], argv[2:]
        else:
            module, argv = argv[0].split("=", 1)[1], argv[1:]
        if "" not in sys.path and "." not in sys.path:
            sys.path.insert(0, "")  # the current folder, as python -m does
        _import(module, "--import")
    return argv


if __name__ == "__main__":
    sys.exit(main())

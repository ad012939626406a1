"""``run_hydra``: a recipe's ``@hydra.main`` function run with ``argv`` as its overrides.

It lives beside the recipes (``torchrl_maf_recipes._hydra``) so that a recipe imports nothing
above the library: ``torchrl_maf.cli`` imports a recipe only to dispatch to it, and no recipe
imports the CLI.
"""

from __future__ import annotations

import re
import sys
from collections.abc import Callable
from typing import Any

from hydra import compose, initialize_config_dir
from hydra.errors import HydraException
from omegaconf import OmegaConf

__all__ = ["command_line_keys", "run_hydra"]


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
    if any(a in ("--help", "-h") for a in argv):  # hydra's help, schema entries left out
        return _help_without_schemas(hydra_main, prog, argv)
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


#: config-group options that are typed schemas for other configs' defaults lists
#: (``algorithm/ddpg_schema``, ``schedule/schedule_schema``), not choices: hidden from
#: ``--help`` and from error messages (the root-level ``train_schema`` and
#: ``lagrange_schema`` of torchrl_maf.training.config are no group options at all)
SCHEMA_SUFFIX = "_schema"


def _drop_schemas(options) -> list[str]:
    return [o for o in options if not str(o).endswith(SCHEMA_SUFFIX)]


def _help_without_schemas(hydra_main, prog: str, argv: list[str]) -> int:
    """Hydra's ``--help``, its group lines (``algorithm: ddpg, ddpg_schema, ...``) without the
    schema entries."""
    import contextlib
    import io

    buf = io.StringIO()
    old = sys.argv
    sys.argv = [prog, *argv]
    code = 0
    try:
        with contextlib.redirect_stdout(buf):
            hydra_main()
    except SystemExit as stop:
        code = int(stop.code or 0)
    finally:
        sys.argv = old
    text, groups = [], True
    for line in buf.getvalue().splitlines():
        if line.startswith("== Config =="):
            groups = False
        m = re.fullmatch(r"(\w[\w/]*): (.+)", line) if groups else None
        if m:
            line = f"{m.group(1)}: {', '.join(_drop_schemas(m.group(2).split(', ')))}"
        text.append(line)
    print("\n".join(text))
    return code


def _check_no_schema_choice(overrides: list[str]) -> None:
    """``algorithm=ddpg_schema`` picks a schema, not an algorithm: one line naming the choices."""
    from hydra.core.global_hydra import GlobalHydra

    for o in overrides:
        group, sep, choice = o.lstrip("+~").partition("=")
        if sep and choice.endswith(SCHEMA_SUFFIX) and "." not in group:
            loader = GlobalHydra.instance().config_loader()
            options = _drop_schemas(loader.get_group_options(group))
            raise ValueError(
                f"{group}={choice!r} is a config schema (the typed defaults other {group} "
                f"configs build on), not a choice; {group} choices: {options}"
            )


def _compose(config_dir: str, config_name: str, overrides: list[str], *, open_keys=()):
    """The composed config of ``overrides``; a one-line ValueError for anything wrong in them."""
    with initialize_config_dir(config_dir=config_dir, version_base=None):
        _check_no_schema_choice(overrides)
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
    text = str(err)
    m = re.search(r"Could not override '([^']+)'", text)
    if m:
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
    text = re.sub(r"\s*Available options in", "; available options in", " ".join(keep))
    return re.sub(rf"\s+\w+{SCHEMA_SUFFIX}\b", "", text)  # schemas are no options


def command_line_keys() -> list[str] | None:
    """The config keys set on hydra's command line; None when not run by hydra (``run(cfg)``):
    a resumed run may change only the keys its command sets."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.core.override_parser.overrides_parser import OverridesParser

    if not HydraConfig.initialized():
        return None
    task = list(HydraConfig.get().overrides.task)
    return [o.key_or_group for o in OverridesParser.create().parse_overrides(task)]

"""The method registry: names the ``torchrl-maf evaluate`` command (and users) can score.

A method is a factory ``factory(env) -> policy``; the protocol calls it with the env the
policy will drive, so planners can take the env's config. ``"policy:X"`` is a learned policy,
resolved in this order (:func:`policy_file`):

1. ``X`` is the name of a policy shipped with the package
   (:func:`torchrl_maf.policies.list_pretrained`: ``iddpg``, ``ddpg``, ``iddpg_maf``, ...);
2. ``X`` is a policy file (``runs/maddpg/<stamp>/policy.pt``) or a run folder holding one
   (``runs/maddpg/<stamp>``);
3. ``X`` is a bare name: the newest run ``runs/X/<stamp>/policy.pt`` under the current working
   directory (``policy:maddpg`` after ``torchrl-maf train-maddpg``).

A shipped name always wins: to score a run of the main recipe named like a shipped policy
(``runs/iddpg/<stamp>``), pass its folder. All load through
:func:`torchrl_maf.policies.load_policy`, which never runs code from the file.

``"NAME+FILTER"`` flies any method behind any registered filter
(:data:`torchrl_maf.filters.FILTERS`): ``straight+maf``, ``safe-bin+maf``, ``fmt+projection``;
for a learned policy the filter replaces the one it was trained with
(``policy:iddpg_maf+projection``; :func:`torchrl_maf.policies.with_filter`).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

from .labels import register_label

__all__ = ["METHODS", "register_method", "resolve_method", "available_methods", "policy_file"]

#: the name of a run folder (:func:`torchrl_maf.training.checkpoint.new_run_dir`):
#: ``YYYYmmdd-HHMMSS``, then ``-N`` for the N-th run started in the same second
_STAMP = re.compile(r"(\d{8}-\d{6})(?:-(\d+))?")


def _straight(env):
    from torchrl_maf.planners import StraightLinePolicy

    return StraightLinePolicy(config=env.config)


def _mvp(env):
    from torchrl_maf.planners import MVPPolicy

    return MVPPolicy(config=env.config)


def _fmt(env):
    from torchrl_maf.planners import FMTPolicy

    return FMTPolicy(config=env.config)


def _safe_bin(env):
    from torchrl_maf.planners import SafeBinPolicy

    return SafeBinPolicy(config=env.config)


#: method name -> factory(env) -> policy
METHODS: dict[str, Callable[[Any], Any]] = {
    "straight": _straight,
    "mvp": _mvp,
    "fmt": _fmt,
    "safe-bin": _safe_bin,
}


def register_method(
    name: str,
    factory: Callable[[Any], Any],
    *,
    overwrite: bool = False,
    label: str | None = None,
) -> None:
    """Add a method: ``factory(env)`` returns a policy writing ``("agents", "action")``;
    ``label`` is its name in report tables and figures (default: ``name``).

    Example:
        >>> from torchrl_maf.planners import MVPPolicy
        >>> register_method("mvp-short", lambda env: MVPPolicy(config=env.config,
        ...                 lookahead_s=120), overwrite=True)
        >>> "mvp-short" in METHODS
        True
    """
    if not isinstance(name, str) or not name or name.startswith("policy:") or "," in name:
        raise ValueError(
            f"method name {name!r} is invalid: expected a non-empty string without "
            "commas that does not start with 'policy:'"
        )
    if not callable(factory):
        raise ValueError(f"factory for method {name!r} is not callable: {factory!r}")
    if name in METHODS and not overwrite:
        raise ValueError(f"method {name!r} is already registered; pass overwrite=True")
    METHODS[name] = factory
    if label is not None:
        register_label(name, label)


def available_methods() -> list[str]:
    """Registered names plus the ``policy:NAME`` and ``NAME+FILTER`` forms."""
    return sorted(METHODS) + ["policy:NAME", "NAME+FILTER"]


def split_filter(name: str) -> tuple[str, str | None]:
    """``"straight+maf"`` -> ``("straight", "maf")``; ``(name, None)`` without a ``+FILTER``
    (a registered method or an existing policy path whose name holds a ``+`` stays whole).

    Raises:
        ValueError: the part after the last ``+`` is not a registered filter.
    """
    if "+" not in name or name in METHODS:
        return name, None
    if name.startswith("policy:") and Path(name[len("policy:") :]).exists():
        return name, None
    base, filt = name.rsplit("+", 1)
    from torchrl_maf.filters import FILTERS

    if filt not in FILTERS:
        raise ValueError(
            f"method {name!r}: unknown filter {filt!r} after '+'; filters: {sorted(FILTERS)}"
        )
    if not base:
        raise ValueError(f"method {name!r}: no method before '+{filt}'")
    return base, filt


def resolve_method(name: str) -> Callable[[Any], Any]:
    """The factory of a method name (``NAME``, ``policy:NAME``, either with ``+FILTER``);
    unknown names raise a one-line ValueError listing the allowed ones.

    Example:
        >>> from torchrl_maf.envs import StormAirspaceEnv
        >>> env = StormAirspaceEnv(num_envs=2, n_aircraft=3, seed=0)
        >>> policy = resolve_method("safe-bin+maf")(env)
        >>> policy(env.reset())["agents", "action_raw"].shape
        torch.Size([2, 3, 1])
    """
    if not isinstance(name, str):
        raise ValueError(f"method {name!r} is invalid: expected a string")
    base, filt = split_filter(name)
    if filt is not None:
        return _behind_filter(resolve_method(base), filt, name)
    if name.startswith("policy:"):
        policy_name = name[len("policy:") :]
        if not policy_name:
            raise ValueError("method 'policy:' needs a name, e.g. 'policy:iddpg_maf'")
        return _pretrained_factory(policy_name)
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; allowed: {available_methods()}")
    return METHODS[name]


def _behind_filter(make: Callable[[Any], Any], filter_name: str, name: str):
    """``make``'s policy with the filter ``filter_name`` (built for the env) behind it; a
    learned policy's own filter is replaced."""
    from torchrl_maf.policies import with_filter

    def factory(env):
        return with_filter(make(env), filter_name, config=env.config)

    factory.__name__ = name
    if hasattr(make, "policy_path"):
        factory.policy_path = make.policy_path
    return factory


def _newest_run(runs: Path) -> Path | None:
    """The newest ``runs/<stamp>[-N]/policy.pt`` of one algorithm's folder, or None.

    Newest by the folder name, which is the run's start time (``YYYYmmdd-HHMMSS``, then the
    ``-N`` of a run started in the same second, compared as a number); folders named
    otherwise and runs without a ``policy.pt`` (not finished yet) are skipped.
    """
    found = []
    for d in runs.iterdir() if runs.is_dir() else ():
        m = _STAMP.fullmatch(d.name)
        if m and (d / "policy.pt").is_file():
            found.append(((m.group(1), int(m.group(2) or 1)), d / "policy.pt"))
    return max(found)[1] if found else None


def policy_file(spec: str) -> Path:
    """The policy file ``"policy:<spec>"`` names (see the module docstring for the order).

    ``spec`` is a shipped policy's name, a policy file, a run folder holding ``policy.pt``,
    or a bare name ``X`` for the newest run ``runs/X/<stamp>/policy.pt`` under the current
    working directory (newest by the folder name: the latest start time, then the highest
    ``-N``). A shipped name wins over ``runs/X/``: pass the run's folder to pick the run.
    Anything else raises a one-line ValueError naming what was searched.
    """
    from torchrl_maf.policies import POLICY_DIR, list_pretrained

    names = list_pretrained()
    if spec in names:
        return POLICY_DIR / f"{spec}.pt"
    path = Path(spec)
    if path.is_file():
        return path
    if (path / "policy.pt").is_file():
        return path / "policy.pt"
    bare = path.name == spec and spec not in (".", "..") and not spec.endswith(".pt")
    if path.is_dir() and not bare:
        raise ValueError(f"method 'policy:{spec}': the folder holds no policy.pt")
    if not bare:
        raise ValueError(
            f"method 'policy:{spec}': no such file or folder (expected a policy file or a "
            "run folder holding policy.pt)"
        )
    runs = Path("runs") / spec
    newest = _newest_run(runs)
    if newest is not None:
        return newest
    raise ValueError(
        f"method 'policy:{spec}': not a shipped policy ({', '.join(names)}) and no run "
        f"{runs}/<YYYYmmdd-HHMMSS>[-N]/policy.pt under {Path.cwd()} (the newest is taken); "
        "or pass a policy file or run folder"
    )


def _pretrained_factory(policy_name: str) -> Callable[[Any], Any]:
    """The factory of ``policy:<policy_name>``; the file is read once now, so a broken one
    fails before any run."""
    from torchrl_maf.policies import load_policy

    path = policy_file(policy_name)
    load_policy(path)  # read it once now: a broken file fails before any run

    def factory(env):
        # the env's config sizes a shared actor for the env's aircraft count
        return load_policy(path, config=env.config, device=env.device)

    factory.__name__ = f"policy:{policy_name}"
    factory.policy_path = path  # the file it resolved to (a bare name: the newest run's)
    return factory

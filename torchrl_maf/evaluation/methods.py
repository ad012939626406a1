"""The method registry: names the ``torchrl-maf evaluate`` command (and users) can score.

A method is a factory ``factory(env) -> policy``; the protocol calls it with the env the
policy will drive, so planners can take the env's config. ``"policy:NAME"`` is a learned policy
shipped with the package (:func:`torchrl_maf.policies.list_pretrained`), ``"policy:PATH"`` a
policy file written by a recipe (``runs/.../policy.pt``); both load through
:func:`torchrl_maf.policies.load_policy`, which never runs code from the file.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

__all__ = ["METHODS", "register_method", "resolve_method", "available_methods"]


def _straight(env):
    from torchrl_maf.planners import StraightLinePolicy

    return StraightLinePolicy(config=env.config)


def _mvp(env):
    from torchrl_maf.planners import MVPPolicy

    return MVPPolicy(config=env.config)


def _fmt(env):
    from torchrl_maf.planners import FMTPolicy

    return FMTPolicy(config=env.config)


#: method name -> factory(env) -> policy
METHODS: dict[str, Callable[[Any], Any]] = {
    "straight": _straight,
    "mvp": _mvp,
    "fmt": _fmt,
}


def register_method(name: str, factory: Callable[[Any], Any], *, overwrite: bool = False) -> None:
    """Add a method: ``factory(env)`` returns a policy writing ``("agents", "action")``.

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


def available_methods() -> list[str]:
    """Registered names plus the ``policy:NAME`` form."""
    return sorted(METHODS) + ["policy:NAME"]


def resolve_method(name: str) -> Callable[[Any], Any]:
    """The factory of a method name; unknown names raise ValueError listing the allowed ones."""
    if not isinstance(name, str):
        raise ValueError(f"method {name!r} is invalid: expected a string")
    if name.startswith("policy:"):
        policy_name = name[len("policy:") :]
        if not policy_name:
            raise ValueError("method 'policy:' needs a name, e.g. 'policy:iddpg_maf'")
        return _pretrained_factory(policy_name)
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; allowed: {available_methods()}")
    return METHODS[name]


def _pretrained_factory(policy_name: str) -> Callable[[Any], Any]:
    """``policy:NAME`` (a shipped policy) or ``policy:PATH`` (a policy file a recipe wrote)."""
    from pathlib import Path

    from torchrl_maf.policies import list_pretrained, load_policy

    names = list_pretrained()
    path = Path(policy_name)
    if policy_name not in names and not path.is_file():
        hint = "no such file" if policy_name.endswith(".pt") else f"shipped: {names}"
        raise ValueError(
            f"method 'policy:{policy_name}': not a shipped policy nor a policy file ({hint})"
        )
    if policy_name in names:
        from torchrl_maf.policies import POLICY_DIR

        path = POLICY_DIR / f"{policy_name}.pt"
    load_policy(path)  # read it once now: a broken file fails before any run

    def factory(env):
        # the env's config sizes a shared actor for the env's aircraft count
        return load_policy(path, config=env.config)

    factory.__name__ = f"policy:{policy_name}"
    return factory

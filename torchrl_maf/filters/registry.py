"""Filters by name, so that configs swap them without code changes."""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

from storm_airspace import AirspaceConfig

from .base import ActionFilter, IdentityFilter, ProjectionFilter
from .mafnet import MAFNet

__all__ = ["FILTERS", "filter_options", "make_filter", "register_filter"]

#: factory parameters that are not options a config sets
_NOT_OPTIONS = {"config", "in_keys", "out_keys", "device", "kwargs"}


def _maf(variant: str) -> Callable[..., ActionFilter]:
    def factory(
        *, config: AirspaceConfig, path: str | None = None, escape: bool = True, **kwargs
    ) -> ActionFilter:
        return MAFNet.from_pretrained(path, variant=variant, config=config, escape=escape, **kwargs)

    factory.__doc__ = f"The pre-trained MAF-Net, variant {variant!r} (frozen)."
    return factory


#: name -> factory(config=AirspaceConfig, **kwargs) returning an ActionFilter
FILTERS: dict[str, Callable[..., ActionFilter]] = {
    "identity": IdentityFilter,
    "projection": ProjectionFilter,
    "maf": _maf("full"),
    "maf_h1": _maf("h1"),
    "maf_h2": _maf("h2"),
    "maf_h3": _maf("h3"),
}


def register_filter(
    name: str, factory: Callable[..., ActionFilter], *, overwrite: bool = False
) -> None:
    """Add a filter factory under ``name``; it is called as ``factory(config=cfg, **kwargs)``.

    Raises:
        ValueError: ``name`` is taken (and ``overwrite`` is False) or not a non-empty string.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"filter name {name!r} is invalid: expected a non-empty string")
    if not callable(factory):
        raise ValueError(f"factory {factory!r} for filter {name!r} is not callable")
    if name in FILTERS and not overwrite:
        raise ValueError(
            f"filter {name!r} is already registered; pass overwrite=True to replace it"
        )
    FILTERS[name] = factory


def make_filter(name: str, *, config: AirspaceConfig | None = None, **kwargs) -> ActionFilter:
    """The filter registered as ``name``, for ``config`` (default ``AirspaceConfig()``).

    Args:
        name: one of ``FILTERS``: "identity", "projection", "maf" (the pre-trained MAF-Net,
            all three heads), "maf_h1", "maf_h2", "maf_h3" (one head each: the ablation),
            or a registered name.
        config: the airspace config (mask layout, observation layout).
        **kwargs: passed to the factory (e.g. ``margin_deg`` of "projection", ``path`` and
            ``device`` of the MAF-Net ones, ``in_keys`` / ``out_keys`` of all).

    Example:
        >>> make_filter("projection").differentiable
        False
        >>> make_filter("maf_h1").variant
        'h1'
    """
    if name not in FILTERS:
        raise ValueError(f"unknown filter {name!r}; allowed: {sorted(FILTERS)}")
    try:
        return FILTERS[name](config=config or AirspaceConfig(), **kwargs)
    except FileNotFoundError as err:  # MAF-Net without its pre-trained checkpoint
        raise ValueError(f"filter={name!r}: {err}") from None
    except TypeError as err:  # an option the factory does not take
        raise ValueError(f"filter={name!r}: {err}") from None


def filter_options(name: str) -> dict[str, Any]:
    """The options of filter ``name`` a config may set: its factory's keyword defaults.

    Example:
        >>> filter_options("maf")
        {'path': None, 'escape': True}
    """
    if name not in FILTERS:
        raise ValueError(f"filter={name!r} is invalid; allowed: {sorted(FILTERS)}")
    out = {}
    for p in inspect.signature(FILTERS[name]).parameters.values():
        if p.name in _NOT_OPTIONS or p.kind in (p.VAR_KEYWORD, p.VAR_POSITIONAL):
            continue
        if p.default is not inspect.Parameter.empty:
            d = p.default
            out[p.name] = d if isinstance(d, (bool, int, float, str, type(None))) else None
    return out

"""Names and grouping of results, shared by the report's tables and its figures.

Method labels and their table order, the scenario family of a result and the sigma sweeps:
one module that both :mod:`.report` and :mod:`.plots` import, so neither imports the other.
"""

from __future__ import annotations

import re
from collections import defaultdict

from storm_airspace import config_family

from .protocol import EvaluationResult

__all__ = [
    "PAPER_PRESETS",
    "family",
    "method_key",
    "method_label",
    "method_order",
    "register_label",
    "sweeps",
]

_LABELS = {
    "straight": "Straight line",
    "straight+maf": "Straight + MAF-Net",
    "mvp": "MVP",
    "fmt": "FMT*",
    "safe_bin": "Safe-bin rule",
    "safe_bin+maf": "Safe-bin rule + MAF-Net",
    "ddpg": "DDPG",
    "iddpg": "IDDPG",
    "iddpg_maf": "IDDPG-MAF",
    "maf_h1": "IDDPG-MAF_H1",
    "maf_h2": "IDDPG-MAF_H2",
    "maf_h3": "IDDPG-MAF_H3",
    "maf_full": "IDDPG-MAF_Full",
    "maddpg": "MADDPG (TorchRL)",
    "iddpg_torchrl": "DDPG, local critics (TorchRL)",
    "mappo": "MAPPO (TorchRL)",
    "ippo": "IPPO (TorchRL)",
    "mappo_lag": "MAPPO-Lagrangian (TorchRL PPO + cost critic)",
    "ippo_lag": "IPPO-Lagrangian (TorchRL PPO + cost critic)",
    # the shipped library baselines trained behind MAF-Net (policy:mappo_maf, ...)
    "maddpg_maf": "MADDPG (TorchRL) + MAF-Net",
    "mappo_maf": "MAPPO (TorchRL) + MAF-Net",
    "ippo_maf": "IPPO (TorchRL) + MAF-Net",
}
#: filter names as report labels show them after a method's (``NAME+FILTER``)
FILTER_LABELS = {
    "identity": "no filter",
    "projection": "projection",
    "maf": "MAF-Net",
    "maf_h1": "MAF-Net H1",
    "maf_h2": "MAF-Net H2",
    "maf_h3": "MAF-Net H3",
}
_ORDER = [
    "straight",
    "straight+maf",
    "mvp",
    "fmt",
    "safe_bin",
    "safe_bin+maf",
    "maddpg",
    "maddpg_maf",
    "iddpg_torchrl",
    "mappo",
    "mappo_maf",
    "mappo_lag",
    "ippo",
    "ippo_maf",
    "ippo_lag",
    "ddpg",
    "iddpg",
    "iddpg_maf",
    "maf_h1",
    "maf_h2",
    "maf_h3",
    "maf_full",
]
#: Table 2 settings: preset -> number of aircraft, in both scenario families
PAPER_PRESETS = {f"{fam}-n{n}": n for fam in ("paper", "stress") for n in (4, 6, 8)}


def family(res: EvaluationResult) -> str:
    """The scenario family a result flew (``paper``, ``stress`` or ``custom``), read from
    its stored config: older files call stress-family presets ``paper-*``."""
    try:
        return config_family(res.config)
    except (TypeError, ValueError):
        return "custom"


#: a run folder's name (``YYYYmmdd-HHMMSS[-N]``, training.checkpoint.new_run_dir)
_STAMP = re.compile(r"\d{8}-\d{6}(?:-\d+)?")


def _run(method: str) -> tuple[str, str] | None:
    """(algorithm, stamp) of ``policy:.../<algorithm>/<stamp>[/policy.pt]``, else None."""
    if not method.startswith("policy:"):
        return None
    parts = [p for p in method.split(":", 1)[1].replace("\\", "/").split("/") if p]
    if parts and parts[-1] == "policy.pt":
        parts = parts[:-1]
    if len(parts) >= 2 and _STAMP.fullmatch(parts[-1]):
        return parts[-2], parts[-1]
    return None


def method_key(method: str) -> str:
    """Normalised key of a method name: ``"policy:IDDPG-MAF"`` -> ``"iddpg_maf"``; a run
    folder or its policy file (``"policy:runs/maddpg/<stamp>[/policy.pt]"``) -> its
    algorithm's key (``"maddpg"``), as the run's own ``eval.json`` is named."""
    run = _run(method)
    if run is not None:
        return method_key(run[0])
    m = method.split(":", 1)[1] if method.startswith("policy:") else method
    m = m.strip().lower().replace("-", "_").replace(" ", "_")
    for prefix in ("iddpg_maf_", "iddpg_", "iddpg_maf+maf_"):  # iddpg_maf+maf_h1: a run of
        tail = m[len(prefix) :]  # `torchrl-maf train filter=maf_h1`, the ablation's variant
        if m.startswith(prefix) and tail in ("h1", "h2", "h3", "full"):
            return f"maf_{tail}"
    return m


def method_label(method: str) -> str:
    """Display name of a method (its key's label, or the name itself); a run folder's adds
    its stamp: ``"policy:runs/maddpg/20260101-120000"`` -> ``"MADDPG (TorchRL), run
    20260101-120000"``."""
    run = _run(method)
    if run is not None:  # the run folder's name: the algorithm, +FILTER unless its default
        return f"{method_label(run[0])}, run {run[1]}"
    key = method_key(method)
    if key not in _LABELS and "+" in key:  # NAME+FILTER: the method's label, then the filter's
        base, filt = method.rsplit("+", 1)
        return f"{method_label(base)} + {FILTER_LABELS.get(filt, filt)}"
    return _LABELS.get(key, method)


def register_label(method: str, label: str) -> None:
    """Give ``method`` (a method or policy name) its display ``label``; it sorts after the
    built-in methods, in registration order. :func:`~.methods.register_method` calls this
    with its ``label`` argument.

    Example:
        >>> register_label("mvp-short", "MVP, 2 min look-ahead")
        >>> method_label("mvp-short")
        'MVP, 2 min look-ahead'
    """
    key = method_key(method)
    _LABELS[key] = str(label)
    if key not in _ORDER:
        _ORDER.append(key)


def method_order(method: str) -> tuple:
    """Sort key of a method: table order (the order of :data:`_ORDER`), then the name."""
    k = method_key(method)
    if k not in _ORDER and "+" in k:  # NAME+FILTER right after NAME
        base = method_key(k.rsplit("+", 1)[0])
        if base in _ORDER:
            return (_ORDER.index(base) + 0.5, method)
    return (_ORDER.index(k) if k in _ORDER else len(_ORDER), method)


def sweeps(results) -> dict[tuple[str, str], list[EvaluationResult]]:
    """Results of one method and setting flown at more than one sigma, by (method, setting)."""
    groups = defaultdict(list)
    for r in results:
        groups[(r.method, r.preset or "scenario")].append(r)
    return {
        k: sorted(v, key=lambda r: r.sigma)
        for k, v in groups.items()
        if len({r.sigma for r in v}) > 1
    }

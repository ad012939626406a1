"""Names and grouping of results, shared by the report's tables and its figures.

Method labels and their table order, the scenario family of a result and the sigma sweeps:
one module that both :mod:`.report` and :mod:`.plots` import, so neither imports the other.
"""

from __future__ import annotations

from collections import defaultdict

from storm_airspace import config_family

from .protocol import EvaluationResult

__all__ = ["PAPER_PRESETS", "family", "method_key", "method_label", "method_order", "sweeps"]

_LABELS = {
    "straight": "Straight line",
    "straight+maf": "Straight + MAF-Net",
    "mvp": "MVP",
    "fmt": "FMT*",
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
}
_ORDER = [
    "straight",
    "straight+maf",
    "mvp",
    "fmt",
    "maddpg",
    "iddpg_torchrl",
    "mappo",
    "ippo",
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


def method_key(method: str) -> str:
    """Normalised key of a method name: ``"policy:IDDPG-MAF"`` -> ``"iddpg_maf"``."""
    m = method.split(":", 1)[1] if method.startswith("policy:") else method
    m = m.strip().lower().replace("-", "_").replace(" ", "_")
    for prefix in ("iddpg_maf_", "iddpg_"):
        tail = m[len(prefix) :]
        if m.startswith(prefix) and tail in ("h1", "h2", "h3", "full"):
            return f"maf_{tail}"
    return m


def method_label(method: str) -> str:
    """Display name of a method (its key's label, or the name itself)."""
    return _LABELS.get(method_key(method), method)


def method_order(method: str) -> tuple:
    """Sort key of a method: table order (the order of :data:`_ORDER`), then the name."""
    k = method_key(method)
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

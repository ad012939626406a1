"""The config a resumed run continues with: the stored one, merged with what this
invocation may change (:data:`RESUME_OVERRIDABLE`), refusing any other difference."""

from __future__ import annotations

import copy
from typing import Any

__all__ = ["INVOCATION_KEYS", "RESUME_OVERRIDABLE", "resume_config"]

#: config keys of one invocation: a resumed run takes them from this one, never from the stored
INVOCATION_KEYS = ("resume", "run_dir", "stop_after")
#: config keys a resumed run may change (how it runs now, not what it trains); set on the
#: command line they win over the stored values, otherwise the stored values stay
RESUME_OVERRIDABLE = (
    "resume",
    "run_dir",
    "stop_after",
    "progress_bar",
    "figures",
    "torch_threads",
    "device",
    "collector",
    "logger",
    "checkpoint",
    "eval.every",
    "eval.final_runs",
)


def _leaves(node: Any, prefix: str = "") -> dict[str, Any]:
    """``{"a.b": value}`` for every leaf of nested dicts (an empty dict is a leaf)."""
    if isinstance(node, dict) and node:
        out: dict[str, Any] = {}
        for k, v in node.items():
            out.update(_leaves(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: node} if prefix else {}


def _under(key: str, roots) -> bool:
    return any(key == r or key.startswith(r + ".") for r in roots)


_MISSING = object()


def _get(tree: dict, key: str) -> Any:
    node: Any = tree
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return _MISSING
        node = node[part]
    return node


def resume_config(
    stored: dict[str, Any],
    current: dict[str, Any],
    *,
    changed: list[str] | None = None,
    source: str = "the checkpoint",
    groups: tuple[str, ...] = (),
    overridable: tuple[str, ...] = RESUME_OVERRIDABLE,
) -> dict[str, Any]:
    """The config a resumed run continues with: its stored one, bar :data:`RESUME_OVERRIDABLE`.

    Args:
        stored: the checkpoint's config (the run's own).
        current: the config of this invocation.
        changed: the keys this invocation set explicitly (hydra's command-line overrides; a
            config group such as ``algorithm`` stands for its whole subtree): each must agree
            with the stored config unless it is overridable; every other key comes from the
            stored config. None: every key of ``current`` counts as set (``run(cfg)``).
        source: the checkpoint, for the message.
        groups: hydra config groups (``algorithm``, ``filter``) whose stored node is taken
            whole: this invocation's default choice may be another member of the group, whose
            keys the stored run has no place for.
        overridable: the keys that may change (default :data:`RESUME_OVERRIDABLE`, ``train``'s;
            another recipe names its own).

    Returns:
        ``stored``, with :data:`INVOCATION_KEYS` and the overridable keys that were set taken
        from ``current``, plus the keys of ``current`` the stored config has no place for
        (added to the recipe since: their defaults).

    Raises:
        ValueError: one line listing the keys that differ, ``key: old -> new``.
    """
    old, new = _leaves(stored), _leaves(current)
    _check_unchanged(old, new, stored, current, changed, source, groups, overridable)

    def take(key: str) -> bool:  # from this invocation rather than the stored config
        return _under(key, INVOCATION_KEYS) or (
            _under(key, overridable) and (changed is None or _under(key, changed))
        )

    out = copy.deepcopy(stored)
    for key, value in new.items():
        if _under(key, groups) and _get(stored, key.split(".")[0]) is not _MISSING:
            continue  # the stored group member, as it was
        if take(key) or _get(stored, key) is _MISSING:
            # set now, or new to the recipe since the run started (its default now); a key
            # below a stored leaf is skipped rather than replacing the leaf
            node = out
            *parents, last = key.split(".")
            for part in parents:
                node = node.setdefault(part, {})
                if not isinstance(node, dict):
                    break
            else:
                node[last] = copy.deepcopy(value)
    for key in old:  # keys set now that this invocation does not have any more
        if take(key) and key not in new:
            *parents, last = key.split(".")
            parent = _get(out, ".".join(parents)) if parents else out
            if isinstance(parent, dict):
                parent.pop(last, None)
    return out


def _check_unchanged(
    old: dict[str, Any],
    new: dict[str, Any],
    stored: dict[str, Any],
    current: dict[str, Any],
    changed: list[str] | None,
    source: str,
    groups: tuple[str, ...],
    overridable: tuple[str, ...],
) -> None:
    """Refuse (one line, ``key: old -> new``) a key that differs between the stored config
    (leaves ``old``) and this invocation's (``new``) and may not change (the arguments are
    :func:`resume_config`'s)."""
    diffs = []
    for key in sorted(set(old) | set(new)):
        if _under(key, overridable) or (changed is not None and not _under(key, changed)):
            continue
        if changed is None and _under(key, groups) and key not in old:
            continue  # another member's key: the group's own leaves are compared
        a, b = old.get(key, _MISSING), new.get(key, _MISSING)
        if a is _MISSING and b == {} and isinstance(_get(stored, key), dict):
            continue  # an empty group (env.overrides: {}) next to the stored one's entries
        if b is _MISSING and a == {} and isinstance(_get(current, key), dict):
            continue
        if a != b:
            shown = ["(absent)" if v is _MISSING else repr(v) for v in (a, b)]
            diffs.append(f"{key}: {shown[0]} -> {shown[1]}")
    if diffs:
        more = f" and {len(diffs) - 6} more" if len(diffs) > 6 else ""
        free = ", ".join(
            k + (".*" if k in ("logger", "checkpoint") else "")
            for k in overridable
            if k not in ("resume", "run_dir")
        )
        raise ValueError(
            f"resume: {source} was trained with other settings ({'; '.join(diffs[:6])}{more}); "
            f"a resumed run keeps its stored config and only {free} may change: "
            "drop those overrides, or start a new run"
        )

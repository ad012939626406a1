"""Docstrings as plain terminal text, for ``--help`` (a leaf module: imports nothing of ours)."""

from __future__ import annotations

import re

__all__ = ["plain"]


def plain(doc: str | None, *, first_line: bool = False) -> str:
    """``doc`` without reST markup: ````x```` and :role:`x` become x, a closing ``::`` ``:``.

    Example:
        >>> plain("``torchrl-maf report``: see :func:`evaluate`. Example::")
        'torchrl-maf report: see evaluate. Example:'
    """
    text = (doc or "").strip()
    if first_line:
        text = text.split("\n")[0]
    text = re.sub(r":[a-z]+:`~?([^`]+)`", r"\1", text)
    text = re.sub(r"``([^`]+)``", r"\1", text)
    return re.sub(r"::$", ":", text, flags=re.M)

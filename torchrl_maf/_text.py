"""Command-line text: docstrings as plain ``--help`` text, one-line argument errors.

A leaf module: it imports nothing of ours, so every command can use it.
"""

from __future__ import annotations

import argparse
import re

__all__ = ["plain", "ArgumentParser"]


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose errors are one line on stderr, exit status 2.

    argparse prints the whole usage block before its error; every command of the project
    reports a bad input in one line instead (``--help`` still shows the usage).
    """

    def error(self, message: str):  # noqa: D102 - argparse's hook
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")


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

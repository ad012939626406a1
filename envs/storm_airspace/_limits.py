"""Limits on input files: bounded work, and one line naming the file for any malformed input.

Every reader of a file a user hands over (scenario files, BlueSky ``.scn`` files, result
files) goes through these helpers, so that a broken or hostile file costs bounded time and
memory and ends in one ``ValueError`` line that names the file: never a traceback, a warning
or a hang. The limits, stated in docs/environment.md ("Limits on input files"):

- :func:`read_text_limited`: a regular file of at most :data:`MAX_FILE_BYTES` (16 MiB),
  checked on its ``os.stat`` size before reading (and again while reading), UTF-8 text;
- :func:`json_loads_limited`: at most :data:`MAX_DEPTH` (64) levels of nested ``[ ]`` and
  ``{ }``, checked by a scan before parsing;
- :func:`yaml_safe_load_limited`: YAML's safe subset, with at most :data:`MAX_ALIASES` (100)
  aliases, :data:`MAX_DEPTH` levels of nesting and :data:`MAX_YAML_NODES` (100 000) values
  once aliases are expanded, all counted while the document is composed, before any Python
  object is built: a "billion laughs" file stops at its first 100 000 values;
- :func:`echo`: a value in an error message, cut to :data:`MAX_ECHO` (80) characters; a
  parser's own message is cut to :data:`MAX_MESSAGE` (200) characters (:func:`one_line`).

Standard library and PyYAML only (imported when first needed): the simulator layer uses this.
"""

from __future__ import annotations

import json
import os
import re
import reprlib
import stat
from itertools import accumulate
from typing import Any

__all__ = [
    "MAX_FILE_BYTES",
    "MAX_DEPTH",
    "MAX_ALIASES",
    "MAX_YAML_NODES",
    "MAX_LINE_CHARS",
    "MAX_ECHO",
    "MAX_MESSAGE",
    "read_text_limited",
    "json_loads_limited",
    "yaml_safe_load_limited",
    "echo",
    "clip",
    "one_line",
]

#: largest input file (bytes): scenario, ``.scn`` and result files are kilobytes to megabytes
MAX_FILE_BYTES = 16 * 2**20
#: deepest nesting of lists and mappings in a JSON or YAML file (scenario files need 3)
MAX_DEPTH = 64
#: most YAML aliases (``*name``) in one file
MAX_ALIASES = 100
#: most YAML values (nodes, aliases expanded) in one file: about 9 000 aircraft with storms;
#: the pure-Python YAML parser takes seconds per 100 000, so bigger scenarios are for JSON
MAX_YAML_NODES = 100_000
#: longest line of a text format (``.scn``): a BlueSky polygon of 4 000 vertices fits
MAX_LINE_CHARS = 100_000
#: longest echo of a value in an error message (characters)
MAX_ECHO = 80
#: longest message of a parser quoted in an error message (characters)
MAX_MESSAGE = 200


# ----------------------------------------------------------------------------- messages
class _Echo(reprlib.Repr):
    """reprlib's bounded repr: a few items per level, a few levels, so that the work does not
    grow with the value (a list shared a billion times over through YAML aliases is cheap
    to hold and endless to print)."""

    def __init__(self) -> None:
        super().__init__()
        self.maxlevel = 3
        self.maxtuple = self.maxlist = self.maxarray = self.maxdict = 6
        self.maxset = self.maxfrozenset = self.maxdeque = 6
        self.maxstring = self.maxother = MAX_ECHO
        self.maxlong = 40

    def repr_int(self, x: int, level: int) -> str:
        # repr of an int over 4300 digits raises ValueError (Python's conversion limit)
        if x.bit_length() > 128:
            digits = int(x.bit_length() * 0.30103) + 1
            return f"<an integer of about {digits} digits>"
        return super().repr_int(x, level)


_ECHO = _Echo()


def clip(text: str, n: int = MAX_MESSAGE) -> str:
    """``text`` cut to at most ``n`` characters, ending in ``...`` where it was cut.

    Example:
        >>> clip("abcdefgh", 6)
        'abc...'
    """
    return text if len(text) <= n else text[: max(n - 3, 0)] + "..."


def echo(value: Any, n: int = MAX_ECHO) -> str:
    """The repr of ``value`` for an error message: at most ``n`` characters, one line, and
    bounded work whatever the value (huge, deeply nested, shared through aliases).

    Example:
        >>> echo("x" * 1000, 12)
        "'xxxxxxxx..."
        >>> echo([[1, 2]] * 10**6)
        '[[1, 2], [1, 2], [1, 2], [1, 2], [1, 2], [1, 2], ...]'
        >>> echo(10**5000)
        '<an integer of about 5001 digits>'
    """
    try:
        text = _ECHO.repr(value)
    except Exception:  # noqa: BLE001 - a value whose repr fails still gets named
        text = f"<{type(value).__name__}>"
    # reprlib keeps a string's own line breaks escaped, but an object's repr may have some
    return clip(" ".join(text.split()) if "\n" in text else text, n)


def one_line(err: BaseException, n: int = MAX_MESSAGE) -> str:
    """An exception as one line of at most ``n`` characters: YAML's parser errors span several
    (with a source excerpt), and a parser may quote the input at any length.

    Example:
        >>> one_line(ValueError("first line\\n  second line"))
        'first line'
    """
    problem, mark = getattr(err, "problem", None), getattr(err, "problem_mark", None)
    if problem and mark is not None:  # yaml.MarkedYAMLError
        context = getattr(err, "context", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}"
        text = f"{context + ': ' if context else ''}{problem} at {where}"
    else:
        try:
            lines = str(err).splitlines()
        except Exception:  # noqa: BLE001 - str() of an exception can fail too
            lines = []
        text = next((line.strip() for line in lines if line.strip()), "") or type(err).__name__
    return clip(" ".join(text.split()), n)


def _size(n: int) -> str:
    if n < 2**20:
        return f"{n} bytes"
    mib = n / 2**20
    return f"{mib:g} MiB" if mib == int(mib) else f"{mib:.1f} MiB"


# ----------------------------------------------------------------------------- reading
def read_text_limited(
    path: str | os.PathLike, *, what: str, max_bytes: int = MAX_FILE_BYTES
) -> str:
    """The text of a regular file of at most ``max_bytes`` bytes, decoded as UTF-8, with
    universal newlines (as ``Path.read_text``).

    The size is checked on ``os.stat`` before anything is read, and again while reading (a
    file may grow), so a huge file costs nothing; a FIFO or device (whose reading may never
    end) is refused.

    Args:
        path: the file.
        what: what the file is, for the messages: ``"scenario file"`` gives ``scenario file
            'x.yaml' is 190.5 MiB; the limit is 16 MiB``.
        max_bytes: the size limit (default :data:`MAX_FILE_BYTES`).

    Raises:
        FileNotFoundError: nothing at ``path`` (``{what} 'x' does not exist``).
        ValueError: (one line naming the file) not a regular file, too big, unreadable, or not
            UTF-8 text.

    Example:
        >>> read_text_limited("/nonexistent/x.yaml", what="scenario file")
        Traceback (most recent call last):
        ...
        FileNotFoundError: scenario file '/nonexistent/x.yaml' does not exist
    """
    label = f"{what} {str(path)!r}"
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise FileNotFoundError(f"{label} does not exist") from None
    except (OSError, ValueError) as err:  # ValueError: a NUL in the path
        raise ValueError(f"{label} could not be read: {one_line(err)}") from None
    if stat.S_ISDIR(st.st_mode):
        raise ValueError(f"{label} is not a file (it is a folder)")
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"{label} is not a regular file (a pipe or device may never end)")
    limit = f"the limit is {_size(max_bytes)}"
    if st.st_size > max_bytes:
        raise ValueError(f"{label} is {_size(st.st_size)}; {limit}")
    try:
        with open(path, "rb") as f:
            data = f.read(max_bytes + 1)
    except OSError as err:
        raise ValueError(f"{label} could not be read: {one_line(err)}") from None
    if len(data) > max_bytes:
        raise ValueError(f"{label} is larger than {_size(max_bytes)} (it grew while read); {limit}")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ValueError(
            f"{label} could not be read: not UTF-8 text (byte 0x{data[err.start]:02x} at "
            f"offset {err.start})"
        ) from None
    return text.replace("\r\n", "\n").replace("\r", "\n") if "\r" in text else text


# ----------------------------------------------------------------------------- JSON
#: a JSON string (the unrolled form: linear time, no backtracking)
_JSON_STRING = re.compile(r'"[^"\\]*(?:\\.[^"\\]*)*"', re.DOTALL)
_NOT_BRACKET = re.compile(r"[^\[\]{}]+")
_STEP = {"[": 1, "{": 1, "]": -1, "}": -1}


def _json_depth_exceeds(text: str, limit: int) -> bool:
    """Whether the brackets of ``text`` (outside strings) nest deeper than ``limit``: C-speed
    passes (regular expressions, ``accumulate``), in chunks so that a file of nothing but
    ``[`` stops at its first chunk."""
    brackets = _NOT_BRACKET.sub("", _JSON_STRING.sub("", text))
    level, chunk = 0, 1 << 16
    for i in range(0, len(brackets), chunk):
        run = list(accumulate(map(_STEP.__getitem__, brackets[i : i + chunk]), initial=level))
        if max(run) > limit:
            return True
        level = run[-1]
    return False


def json_loads_limited(text: str, *, where: str) -> Any:
    """``json.loads(text)``, refusing more than :data:`MAX_DEPTH` levels of nesting before
    parsing (the values a deeper file makes would break recursive code after it: repr,
    numpy, the checks of its fields).

    Args:
        text: the JSON text.
        where: names the file in the messages: ``scenario file 'x.json'`` gives
            ``scenario file 'x.json' could not be parsed: ...``.

    Raises:
        ValueError: (one line) ``{where} could not be parsed: why``.

    Example:
        >>> json_loads_limited('{"a": [1, 2]}', where="f.json")
        {'a': [1, 2]}
        >>> json_loads_limited("[" * 100 + "]" * 100, where="f.json")
        Traceback (most recent call last):
        ...
        ValueError: f.json could not be parsed: more than 64 levels of nested [ ] and { }
    """
    if _json_depth_exceeds(text, MAX_DEPTH):
        raise ValueError(
            f"{where} could not be parsed: more than {MAX_DEPTH} levels of nested [ ] and {{ }}"
        )
    try:
        return json.loads(text)
    except RecursionError:  # not expected below MAX_DEPTH; a one-line error all the same
        raise ValueError(f"{where} could not be parsed: nested too deeply") from None
    except (ValueError, TypeError) as err:  # JSONDecodeError; ints over 4300 digits
        raise ValueError(f"{where} could not be parsed: {one_line(err)}") from None


# ----------------------------------------------------------------------------- YAML
class _Refused(Exception):
    """A limit of :func:`yaml_safe_load_limited` reached while composing (why, YAML mark)."""

    def __init__(self, why: str, mark: Any) -> None:
        super().__init__(why)
        self.why, self.mark = why, mark


_LOADER: list = []


def _loader_class():
    """yaml.SafeLoader with the limits counted in ``compose_node``, which composes each node
    (and follows each alias) before any Python object is constructed. Made on first use so
    that importing this module does not import PyYAML."""
    if _LOADER:
        return _LOADER[0]
    import yaml

    class _LimitedLoader(yaml.SafeLoader):
        def __init__(self, stream: str) -> None:
            super().__init__(stream)
            self._depth = 0
            self._aliases = 0
            self._nodes = 0  # values so far, every alias counted as the values it stands for
            self._expanded: dict[str, int] = {}  # anchor -> its node's values, once complete

        def _count(self, n: int, event) -> None:
            self._nodes += n
            if self._nodes > MAX_YAML_NODES:
                raise _Refused(
                    f"more than {MAX_YAML_NODES} values (aliases expanded)", event.start_mark
                )

        def compose_node(self, parent, index):
            event = self.peek_event()
            if isinstance(event, yaml.AliasEvent):
                self._aliases += 1
                if self._aliases > MAX_ALIASES:
                    raise _Refused(f"more than {MAX_ALIASES} aliases", event.start_mark)
                size = self._expanded.get(event.anchor)
                if size is None and event.anchor in self.anchors:
                    # a collection that contains itself: endless to expand
                    raise _Refused(
                        f"alias *{clip(event.anchor, MAX_ECHO)} lies inside its own anchor",
                        event.start_mark,
                    )
                self._count(size or 0, event)  # an undefined alias: the composer says so
                return super().compose_node(parent, index)
            self._depth += 1
            try:
                if self._depth > MAX_DEPTH:
                    raise _Refused(f"more than {MAX_DEPTH} levels of nesting", event.start_mark)
                before = self._nodes
                self._count(1, event)
                node = super().compose_node(parent, index)
            finally:
                self._depth -= 1
            anchor = getattr(event, "anchor", None)
            if anchor is not None:
                self._expanded[anchor] = self._nodes - before
            return node

    _LOADER.append(_LimitedLoader)
    return _LimitedLoader


def yaml_safe_load_limited(text: str, *, where: str) -> Any:
    """``yaml.safe_load(text)`` within :data:`MAX_ALIASES`, :data:`MAX_DEPTH` and
    :data:`MAX_YAML_NODES`, counted while composing, before any object is built.

    Args:
        text: the YAML text.
        where: names the file in the messages, as for :func:`json_loads_limited`.

    Raises:
        ValueError: (one line) ``{where} could not be parsed: why at line L, column C``.

    Example:
        >>> yaml_safe_load_limited("a: &x [1, 2]\\nb: *x\\n", where="f.yaml")
        {'a': [1, 2], 'b': [1, 2]}
        >>> bomb = "a0: &a0 [x, x, x, x, x, x, x, x]\\n" + "".join(
        ...     f"a{k}: &a{k} [{', '.join([f'*a{k - 1}'] * 8)}]\\n" for k in range(1, 9))
        >>> yaml_safe_load_limited(bomb, where="f.yaml")  # 150 million values in 425 bytes
        Traceback (most recent call last):
        ...
        ValueError: f.yaml could not be parsed: more than 100000 values (aliases expanded) at line 6, column 15
    """
    loader = None
    try:
        loader = _loader_class()(text)  # its reader refuses control characters already
        return loader.get_single_data()
    except _Refused as err:
        mark = err.mark
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise ValueError(f"{where} could not be parsed: {err.why}{at}") from None
    except RecursionError:  # not expected below MAX_DEPTH; a one-line error all the same
        raise ValueError(f"{where} could not be parsed: nested too deeply") from None
    except Exception as err:  # noqa: BLE001 - yaml.YAMLError, ints over 4300 digits, ...
        raise ValueError(f"{where} could not be parsed: {one_line(err)}") from None
    finally:
        if loader is not None:
            loader.dispose()

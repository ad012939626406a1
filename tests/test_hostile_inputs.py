"""Bounded work on any input file: scenario files and BlueSky ``.scn`` files.

Every malformed input ends in one ``ValueError`` line (``BlueSkyImportError`` is one) that
names the file, and the line for ``.scn`` files, of bounded length; never a traceback, a
warning, a hang or unbounded memory. The limits are those of ``storm_airspace._limits``
(docs/environment.md, "Limits on input files").
"""

from __future__ import annotations

import json
import random
import re
import time
import warnings

import numpy as np
import pytest
from storm_airspace import Scenario, _limits, load_scenario
from storm_airspace._limits import (
    MAX_ALIASES,
    MAX_DEPTH,
    MAX_ECHO,
    MAX_FILE_BYTES,
    MAX_LINE_CHARS,
    echo,
    json_loads_limited,
    read_text_limited,
    yaml_safe_load_limited,
)
from storm_airspace.bluesky import (
    END_TAG,
    BlueSkyImportError,
    preset_scenarios,
    read_scn,
    scenario_to_scn,
    scn_to_scenario,
)

from torchrl_maf.bluesky import import_ as bluesky_import

#: a message may name the file and add this much
MAX_EXTRA = 400

GOOD = "size_nm: [200, 200]\naircraft:\n  - {entry: [0, 100], exit: [200, 100]}\n"


def _one_line_error(call, path, *, error=ValueError, seconds: float = 20.0) -> str:
    """The message of the error ``call()`` raises, checked: one line naming ``path``, bounded
    in length, within ``seconds``, with warnings as errors."""
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(error) as info:
            call()
    took = time.perf_counter() - t0
    msg = str(info.value)
    assert "\n" not in msg, msg
    assert str(path) in msg, msg
    assert len(msg) <= len(str(path)) + MAX_EXTRA, (len(msg), msg[:500])
    assert took < seconds, (took, msg)
    return msg


# ----------------------------------------------------------------------------- the helpers
def test_echo_is_bounded_for_any_value():
    bomb: list = ["lol"]
    for _ in range(40):  # 2**40 leaves: cheap to hold, endless to print
        bomb = [bomb, bomb]
    deep: list = []
    for _ in range(100_000):
        deep = [deep]
    t0 = time.perf_counter()
    for value in (bomb, deep, "x" * 10**7, 10**5000, {i: i for i in range(10**5)}, b"\0" * 10**6):
        text = echo(value)
        assert len(text) <= MAX_ECHO and "\n" not in text, text
    assert time.perf_counter() - t0 < 2.0
    assert echo("short") == "'short'" and echo([1, 2]) == "[1, 2]"
    assert echo("a\nb") == "'a\\nb'"


def test_json_depth_is_checked_before_parsing():
    ok = "[" * MAX_DEPTH + "]" * MAX_DEPTH
    assert json_loads_limited(ok, where="f.json") == json.loads(ok)
    # brackets inside strings do not count
    assert json_loads_limited(json.dumps({"a": "[" * 1000}), where="f.json") == {"a": "[" * 1000}
    for text in ("[" * (MAX_DEPTH + 1) + "]" * (MAX_DEPTH + 1), "[" * 10**7, '{"a":' * 10**6):
        with pytest.raises(ValueError, match=r"^f\.json could not be parsed: more than 64 levels"):
            json_loads_limited(text, where="f.json")
    with pytest.raises(ValueError, match=r"^f\.json could not be parsed: Expecting"):
        json_loads_limited('{"a": ', where="f.json")
    with pytest.raises(ValueError, match=r"^f\.json could not be parsed: Exceeds the limit"):
        json_loads_limited("1" * 5000, where="f.json")


def test_yaml_aliases_depth_and_values_are_counted_while_composing():
    assert yaml_safe_load_limited("a: &x [1, 2]\nb: *x\n", where="f.yaml") == {
        "a": [1, 2],
        "b": [1, 2],
    }
    many = "a: &x 1\nb: [" + ", ".join(["*x"] * (MAX_ALIASES + 1)) + "]\n"
    with pytest.raises(ValueError, match=r"more than 100 aliases at line 2"):
        yaml_safe_load_limited(many, where="f.yaml")
    with pytest.raises(ValueError, match=r"alias \*x lies inside its own anchor"):
        yaml_safe_load_limited("a: &x [1, *x]\n", where="f.yaml")
    for text in ("[" * 100_000, "a:\n" + "".join(" " * k + "- \n" for k in range(1, 200))):
        with pytest.raises(ValueError, match=r"more than 64 levels of nesting"):
            yaml_safe_load_limited(text, where="f.yaml")
    with pytest.raises(ValueError, match=r"^f\.yaml could not be parsed: .* at line 2, column 1$"):
        yaml_safe_load_limited("a: [1, 2\n", where="f.yaml")


def test_read_text_limited_checks_the_size_before_reading(tmp_path):
    big = tmp_path / "big.yaml"
    with open(big, "wb") as f:  # sparse: nothing is written, nothing must be read
        f.truncate(190 * 2**20 + 2**19)
    msg = _one_line_error(lambda: read_text_limited(big, what="scenario file"), big, seconds=1)
    assert msg == f"scenario file {str(big)!r} is 190.5 MiB; the limit is 16 MiB"
    edge = tmp_path / "edge.json"
    with open(edge, "wb") as f:
        f.truncate(MAX_FILE_BYTES)
    assert len(read_text_limited(edge, what="x")) == MAX_FILE_BYTES
    (tmp_path / "crlf.yaml").write_bytes(b"a: 1\r\nb: 2\r")
    assert read_text_limited(tmp_path / "crlf.yaml", what="x") == "a: 1\nb: 2\n"
    with pytest.raises(FileNotFoundError, match="x 'nope' does not exist"):
        read_text_limited("nope", what="x")


# ----------------------------------------------------------------------------- scenario files
def _bomb_yaml(under: str) -> str:
    """A 'billion laughs' scenario: 9 levels of 9 aliases, 9**9 values, in about 600 bytes."""
    levels = ["&l0 [lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    levels += [f"&l{k} [{', '.join([f'*l{k - 1}'] * 9)}]" for k in range(1, 9)]
    nested = "[" + ", ".join(levels) + "]"
    if under == "storms":
        return GOOD + f"storms:\n  - {nested}\n"
    return "size_nm: [200, 200]\naircraft:\n  - {entry: " + nested + ", exit: [200, 100]}\n"


@pytest.mark.parametrize("under", ["storms", "aircraft"])
def test_a_yaml_alias_bomb_is_refused_in_bounded_time(tmp_path, under):
    path = tmp_path / "bomb.yaml"
    path.write_text(_bomb_yaml(under))
    assert path.stat().st_size < 700
    msg = _one_line_error(lambda: load_scenario(path), path, seconds=10)
    assert "more than 100000 values (aliases expanded)" in msg, msg


@pytest.mark.parametrize("under", ["storms", "aircraft", "size_nm"])
def test_a_shared_structure_given_as_a_dict_is_refused_cheaply(under):
    bomb: list = [1.0, 2.0]
    for _ in range(40):
        bomb = [bomb, bomb]  # 2**40 numbers through shared references
    d = {"size_nm": [200, 200], "aircraft": [{"entry": [0, 100], "exit": [200, 100]}]}
    if under == "storms":
        d["storms"] = [bomb]
    elif under == "aircraft":
        d["aircraft"][0]["entry"] = bomb
    else:
        d["size_nm"] = bomb
    t0 = time.perf_counter()
    with pytest.raises(ValueError) as info:
        Scenario.from_dict(d)
    assert time.perf_counter() - t0 < 1.0
    assert under in str(info.value) and len(str(info.value)) < 300, str(info.value)


@pytest.mark.parametrize(
    "name, text, words",
    [
        ("deep.json", '{"size_nm": ' + "[" * 100_000 + "]" * 100_000 + "}", ["64 levels"]),
        ("deep2.json", "[" * 2000 + "]" * 2000, ["64 levels"]),
        ("deep.yaml", "size_nm: " + "[" * 100_000, ["64 levels"]),
        ("deep3.yaml", GOOD + "storms:\n" + "".join(" " * k + "- \n" for k in range(2, 300)),
         ["64 levels"]),
        ("aliases.yaml", "size_nm: &s [200, 200]\naircraft: [" + "*s, " * 101 + "]\n",
         ["100 aliases"]),
        ("hugeint.yaml", GOOD.replace("exit: [200, 100]", "exit: [200, 100], entry_step: "
                                      + "9" * 5000), ["could not be parsed"]),
        ("hugeint.json", '{"size_nm": [200, ' + "9" * 5000 + "]}", ["could not be parsed"]),
        ("bigint.yaml", GOOD + "storms:\n  - {center: [0, 0], semi_major_nm: 1" + "0" * 400
         + ", semi_minor_nm: 1}\n", ["storms[0].semi_major_nm=<an integer of about 401 digits>"]),
        ("bigint.json", json.dumps({"size_nm": [200, 200], "aircraft": [
            {"entry": [0, 100], "exit": [200, 100], "entry_step": 10**4000}]}),
         ["aircraft[0].entry_step=<an integer of about 4001 digits>"]),
        ("longkey.json", json.dumps({"size_nm": [200, 200], "k" * 10**6: 1}),
         ["unknown top-level keys"]),
        ("keys.yaml", GOOD + "".join(f"k{i}: 1\n" for i in range(10_000)) + "1: 2\n",
         ["unknown top-level keys"]),
        ("longstr.yaml", GOOD + "storms: ['" + "x" * 1_000_000 + "']\n",
         ["storms[0]: expected a mapping"]),
        ("longvec.json", json.dumps({"size_nm": [200, 200], "aircraft": [
            {"entry": list(range(10**5)), "exit": [1, 1]}]}), ["aircraft[0].entry"]),
        ("nul.yaml", GOOD + "storms: [\0]\n", ["could not be parsed"]),
        ("tag.yaml", "!!python/object:os.system " + "x" * 100_000 + "\n", ["could not be parsed"]),
        ("latin1.yaml", "size_nm: [200, 200] # \xe9t\xe9\n", None),
    ],
)  # fmt: skip
def test_hostile_scenario_files_are_one_line_errors(tmp_path, name, text, words):
    path = tmp_path / name
    if words is None:  # not UTF-8
        path.write_bytes(text.encode("latin-1"))
        words = ["could not be read: not UTF-8 text (byte 0xe9"]
    else:
        path.write_text(text)
    msg = _one_line_error(lambda: load_scenario(path), path)
    for w in words:
        assert w in msg, msg


def test_a_yaml_file_of_too_many_values_stops_at_the_limit(tmp_path, monkeypatch):
    # the limit lowered from 100 000 (about 5 s of the pure-Python parser on a busy machine)
    monkeypatch.setattr(_limits, "MAX_YAML_NODES", 5000)
    path = tmp_path / "many.yaml"
    path.write_text(GOOD + "storms: [" + "0, " * 1_000_000 + "]\n")
    msg = _one_line_error(lambda: load_scenario(path), path, seconds=5)
    assert "could not be parsed: more than 5000 values (aliases expanded) at line 4" in msg, msg


@pytest.mark.parametrize("suffix", [".yaml", ".json"])
def test_a_huge_scenario_file_is_refused_before_reading(tmp_path, suffix):
    path = tmp_path / f"huge{suffix}"
    with open(path, "wb") as f:
        f.truncate(MAX_FILE_BYTES + 1)
    msg = _one_line_error(lambda: load_scenario(path), path, seconds=1)
    assert msg == f"scenario file {str(path)!r} is 16.0 MiB; the limit is 16 MiB"


def test_limits_leave_ordinary_scenarios_alone(tmp_path):
    cfg, scenarios = preset_scenarios("paper-n8", 0, 1)
    for suffix in (".yaml", ".json"):
        path = tmp_path / f"s{suffix}"
        scenarios[0].save(path)
        back = load_scenario(path)
        np.testing.assert_array_equal(back.entry, scenarios[0].entry)
        np.testing.assert_array_equal(back.storm_center, scenarios[0].storm_center)
    # anchors and aliases within the limits are fine
    path = tmp_path / "anchors.yaml"
    path.write_text(
        "size_nm: &box [200, 200]\naircraft:\n  - {entry: [0, 100], exit: *box}\n"
        "storms:\n  - &s {center: [50, 50], semi_major_nm: 10, semi_minor_nm: 5}\n  - *s\n"
    )
    assert load_scenario(path).n_storms == 2


# ----------------------------------------------------------------------------- .scn files
@pytest.fixture(scope="module")
def exported():
    """An exported paper-n4 file (storms on): (text, scenario)."""
    cfg, (sc,) = preset_scenarios("paper-n4", 3, 1)
    return scenario_to_scn(sc, cfg, meta={"preset": "paper-n4", "seed": 3, "run": 0}), sc


#: whole-file messages, which have no line to name (the rest name FILE:LINE)
WHOLE_FILE = ("no CRE line", "is larger than", "MiB; the limit")
_TOKEN = re.compile(r"[^,\s>:]+")
_WEIRD = [
    "9" * 400,
    "1" + "0" * 5000,
    "-1e308",
    "1e999",
    "nan",
    "NaN",
    "inf",
    "-0",
    "",
    "x@#!",
    "\x00",
    "\x1b[31m",
    "é",
    "7" * 200_000,
    "AC000",
    "[" * 100,
    '{"a": 1}',
    "12:00:00>",
    "\\",
]


def _mutate(text: str, rng: random.Random) -> str:
    """One random damage: a line deleted, duplicated, swapped or cut, the file truncated, a
    token replaced by a huge number, NaN, garbage or a very long token."""
    lines = text.splitlines(keepends=True)
    kind = rng.choice(["delete", "duplicate", "swap", "truncate", "cut", "token", "token", "token"])
    i = rng.randrange(len(lines))
    if kind == "delete":
        del lines[i]
    elif kind == "duplicate":
        lines.insert(rng.randrange(len(lines) + 1), lines[i])
    elif kind == "swap":
        j = rng.randrange(len(lines))
        lines[i], lines[j] = lines[j], lines[i]
    elif kind == "truncate":
        return text[: rng.randrange(len(text))]
    elif kind == "cut":
        lines[i] = lines[i][: rng.randrange(len(lines[i]) + 1)]
    else:
        tokens = list(_TOKEN.finditer(lines[i]))
        if tokens:
            m = rng.choice(tokens)
            lines[i] = lines[i][: m.start()] + rng.choice(_WEIRD) + lines[i][m.end() :]
    return "".join(lines)


def _check_import(path):
    """Import ``path``: the scenario, or the checked one-line message of its refusal."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            return scn_to_scenario(path)
        except ValueError as err:
            msg, kind = str(err), type(err)
    assert kind is BlueSkyImportError, (kind, msg)
    assert "\n" not in msg and len(msg) <= len(str(path)) + MAX_EXTRA, msg[:500]
    if not any(w in msg for w in WHOLE_FILE):
        assert re.match(rf"{re.escape(str(path))}:\d+: ", msg), msg
    else:
        assert msg.startswith(f"{path}: ") or str(path) in msg, msg
    return msg


def test_200_mutations_of_an_exported_file_import_or_are_one_line_errors(tmp_path, exported):
    text, sc = exported
    rng = random.Random(22)
    kinds = {"imported": 0, "refused": 0}
    t0 = time.perf_counter()
    for k in range(200):
        path = tmp_path / f"m{k:03d}.scn"
        mutated = _mutate(text, rng)
        path.write_text(mutated, encoding="utf-8", errors="surrogatepass")
        out = _check_import(path)
        if isinstance(out, str):
            kinds["refused"] += 1
        else:
            kinds["imported"] += 1
            # an accepted file is whole: no aircraft lost or added
            assert out.n_aircraft == sc.n_aircraft, mutated
    assert time.perf_counter() - t0 < 120
    assert kinds["refused"] > 100 and kinds["imported"] > 10, kinds


def test_a_truncated_export_is_refused_wherever_it_is_cut(tmp_path, exported):
    text, sc = exported
    assert text.rstrip().splitlines()[-1].startswith(END_TAG)
    cuts = sorted({m.end() for m in re.finditer("\n", text)} | set(range(1, len(text), 233)))
    path = tmp_path / "cut.scn"
    for cut in cuts:
        path.write_text(text[:cut])
        out = _check_import(path)
        if not isinstance(out, str):  # only the whole file (or all but its last newline)
            assert len(text[:cut].rstrip()) == len(text.rstrip()), cut
            np.testing.assert_array_equal(out.entry_step, sc.entry_step)


@pytest.mark.parametrize(
    "edit, line, words",
    [
        (lambda t: t.replace('"n_aircraft": 4', '"n_aircraft": 5'), 4, ["says 5 aircraft"]),
        (lambda t: t.replace('"n_aircraft": 4', '"n_aircraft": "4"'), 4, ["n_aircraft='4'"]),
        (lambda t: t.replace(" commands\n", "0 commands\n"), -1, ["end line says"]),
        (lambda t: t.replace(" commands\n", " lines\n"), -1, ["bad end line"]),
        (lambda t: t.replace('"dt_s": 12.0', '"dt_s": "x"'), 4, ["header dt_s='x'"]),
        (lambda t: t.replace('"dt_s": 12.0', '"dt_s": 1e-9'), 4, ["header dt_s=1e-09"]),
        (lambda t: t.replace('"size_nm": [200.0, 200.0]', '"size_nm": [1e308, 2]'), 4,
         ["header size_nm=[1e+308, 2]"]),
        (lambda t: t.replace('"ref_lat": 52.0', '"ref_lat": 99'), 4, ["header ref_lat=99"]),
        (lambda t: t.replace('"format": 2', '"format": 3'), 4, ["format=3"]),
        (lambda t: t.replace('"earth_radius_m": 6371000.0, ', ""), 4, ["earth_radius_m"]),
        (lambda t: re.sub(r"# storm_airspace: .*\n", "", t), -1, ["header was lost"]),
        (lambda t: t.replace('# storm_airspace: {', "# storm_airspace: ["), 4,
         ["could not be parsed"]),
        (lambda t: t.replace("00:00:00.00>DT", "9" * 400 + ":00:00.00>DT"), 5, ["bad line"]),
        (lambda t: re.sub(r">CRE AC002,B744,[0-9.]+", ">CRE AC002,B744,1e308", t), None,
         ["AC002", "decimal degrees"]),
        (lambda t: re.sub(r"\n([0-9:.]+)>CRE AC001", r"\n99:00:00.00>CRE AC001", t), None,
         ["AC001 at 356400 s", "beyond the longest episode"]),
        (lambda t: t.replace("ADDWPT AC003,", "ADDWPT AC003," + "7" * 2_000_000 + ","), None,
         ["characters long; the limit is 100000"]),
        (lambda t: t.replace("BANK AC000,", "BANK AC000," + "\\\n" * 200_000), None,
         ["over 100000 characters"]),
    ],
)  # fmt: skip
def test_damaged_exports_name_the_line(tmp_path, exported, edit, line, words):
    text, _ = exported
    damaged = edit(text)
    assert damaged != text
    path = tmp_path / "d.scn"
    path.write_text(damaged)
    msg = _check_import(path)
    assert isinstance(msg, str), "imported"
    if line is not None:
        n = line if line > 0 else len(damaged.splitlines()) + 1 + line
        assert msg.startswith(f"{path}:{n}: "), msg
    for w in words:
        assert w in msg, msg


def test_a_huge_or_odd_scn_file_is_refused_before_reading(tmp_path):
    path = tmp_path / "huge.scn"
    with open(path, "wb") as f:
        f.truncate(MAX_FILE_BYTES + 1)
    for call in (lambda: scn_to_scenario(path), lambda: read_scn(path)):
        msg = _one_line_error(call, path, error=BlueSkyImportError, seconds=1)
        assert msg == f"BlueSky scenario {str(path)!r} is 16.0 MiB; the limit is 16 MiB"
    (tmp_path / "folder.scn").mkdir()
    _one_line_error(lambda: scn_to_scenario(tmp_path / "folder.scn"), tmp_path / "folder.scn")
    binary = tmp_path / "binary.scn"
    binary.write_bytes(b"\xff\xfe 00:00:00.00>DT 12\n")
    assert "not UTF-8" in _one_line_error(lambda: scn_to_scenario(binary), binary)
    long_line = tmp_path / "long.scn"
    long_line.write_text("00:00:00.00>DT 12\n" + "x" * (MAX_LINE_CHARS + 1) + "\n")
    assert _one_line_error(lambda: read_scn(long_line), long_line).startswith(f"{long_line}:2: ")


def test_the_import_command_is_one_line_on_hostile_files(tmp_path, exported, capsys):
    text, _ = exported
    bad = tmp_path / "bad.scn"
    bad.write_text(text.replace("00:00:00.00>DT", "9" * 400 + ":00:00.00>DT"))
    out = tmp_path / "case.yaml"
    assert bluesky_import.main([str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"{bad}:5: bad line" in err and len(err) < 400, err
    assert not out.exists()
    whole = tmp_path / "whole.scn"
    whole.write_text(text)
    assert bluesky_import.main([str(whole), "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert "4 aircraft" in said and "commands read, to line" in said, said

"""Docs whose examples run: the fenced blocks of README.md and docs/*.md, and the doctests.

**Blocks.** Every fenced block of README.md and docs/*.md (not docs/results/**) is run as a
user would copy it, each in a fresh temporary folder (so nothing is written into the repo):

- ``python``: executed as a script;
- ``bash``: every command line (``torchrl-maf ...``, ``python -m MODULE ...``, ``python
  SCRIPT ...``; ``\\`` continuations joined, ``#`` comments dropped) is run in-process through
  the same entry point as the console script, in order, in the same folder; each must exit 0.
  Placeholders such as ``<stamp>`` in a path stand for the newest file the earlier lines made
  there;
- ``yaml``: a scenario file, loaded with ``storm_airspace.load_scenario`` and replayed once;
- ``text``: not code (diagrams, formulas), not run.

A block without a language fails. Sizes are made small by the substitutions below
(``SMALL`` for commands, ``PY_SMALL`` for python), which only shrink counts (runs, iterations,
steps, batch sizes), so each command still runs the same code path.

**Markers**, HTML comments on the line(s) right above a block (invisible on the rendered page):

- ``<!-- docs-test: skip (reason) -->``: not run (a reason is required); "pending fix:
  ..." marks a temporary one;
- ``<!-- docs-test: slow (reason) -->``: run only with ``-m slow``;
- ``<!-- docs-test: file NAME -->``: the block is also written as NAME into every block's
  folder (the scenario file ``my_case.yaml`` that other pages replay);
- ``<!-- docs-test: commands -->``: the README's command list, checked against the CLI.
- ``<!-- docs-test: needs MODULE -->``: skipped, with that reason, where the optional module
  (an extra: ``bluesky``, ``ray``, ``wandb``) is not installed.

**Doctests.** The docstring examples of every module of ``torchrl_maf``, ``storm_airspace``
and ``torchrl_maf_recipes`` run with ``doctest``; at least ``MIN_DOCTEST_EXAMPLES`` must run.
"""

from __future__ import annotations

import contextlib
import doctest
import glob
import importlib
import importlib.util
import os
import pkgutil
import re
import runpy
import shlex
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

LANGS = {"python", "bash", "yaml", "text"}
MARKER = re.compile(r"^<!--\s*docs-test:\s*(\w+)\s*(.*?)\s*-->\s*$")
FENCE = re.compile(r"^(\s*)```\s*([\w+-]*)\s*$")

#: hydra overrides of small sizes, appended to the command (hydra: the last value wins)
TRAIN_SMALL = [
    "schedule.iterations=2",
    "schedule.n_envs=2",
    "schedule.updates_per_batch=2",
    "schedule.batch_size=8",
    "eval.runs=2",
    "eval.final_runs=2",
    "progress_bar=false",
]
#: command (subcommand or ``bench NAME``) -> arguments appended (argparse and hydra: last wins)
SMALL: dict[str, list[str]] = {
    "train": TRAIN_SMALL,
    "pretrain-filter": [
        "train.steps=2",
        "train.batch_size=64",
        "train.eval_every=1",
        "data.n_states=300",
        "data.heldout_states=100",
        "progress_bar=false",
    ],
    "train-mappo": [
        "schedule.iterations=1",
        "schedule.n_envs=2",
        "progress_bar=false",
        "ppo.frames_per_batch=300",
        "ppo.minibatch_size=100",
        "ppo.epochs=1",
        "eval.runs=2",
    ],
    "train-maddpg": [
        "schedule.iterations=1",
        "schedule.n_envs=2",
        "progress_bar=false",
        "ddpg.frames_per_batch=200",
        "ddpg.updates_per_batch=2",
        "ddpg.batch_size=8",
        "eval.runs=2",
    ],
    "evaluate": ["--runs", "2"],
    "demo": ["--runs", "2"],
    "bench env": ["--num-envs", "4", "--n-aircraft", "8", "--steps", "2", "--repeats", "1"]
    + ["--warmup", "2"],
    "bench eval": ["--runs", "2", "--repeats", "1"],
    "bench filter": ["--num-envs", "4", "--repeats", "2"],
    "bench train": ["--n-envs", "2", "--updates", "2", "--repeats", "1"],
}
#: (regex, replacement) applied to command lines before SMALL
COMMAND_SUBS = [(r"\bstop_after=\d+", "stop_after=1")]
#: (regex, replacement) applied to python blocks
PY_SMALL = [(r"\bn_runs=100\b", "n_runs=4")]

MIN_DOCTEST_EXAMPLES = 150


# ---------------------------------------------------------------------------------------------
# parsing


@dataclass
class Block:
    page: Path
    line: int  # 1-based line of the opening fence
    lang: str
    text: str
    markers: dict[str, str] = field(default_factory=dict)

    @property
    def id(self) -> str:
        return f"{self.page.relative_to(ROOT)}:{self.line}"


def parse_blocks(page: Path) -> list[Block]:
    """The fenced blocks of one Markdown page, with the markers right above each."""
    lines = page.read_text().splitlines()
    blocks, i = [], 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        indent, lang = m.group(1), m.group(2)
        markers, j = {}, i - 1
        while j >= 0 and (mk := MARKER.match(lines[j].strip())):
            markers[mk.group(1)] = mk.group(2)
            j -= 1
        body, k = [], i + 1
        while k < len(lines) and lines[k].strip() != "```":
            body.append(lines[k][len(indent) :] if lines[k].startswith(indent) else lines[k])
            k += 1
        if k == len(lines):
            raise AssertionError(f"{page.relative_to(ROOT)}:{i + 1}: unclosed code block")
        blocks.append(Block(page, i + 1, lang, "\n".join(body) + "\n", markers))
        i = k + 1
    return blocks


ALL_BLOCKS = [b for page in PAGES for b in parse_blocks(page)]
FILES = {b.markers["file"]: b.text for b in ALL_BLOCKS if "file" in b.markers}


def commands(text: str) -> list[str]:
    """The command lines of a bash block: continuations joined, comments and blanks dropped."""
    out, cur = [], ""
    for raw in text.splitlines():
        line = raw.rstrip()
        if line.endswith("\\"):
            cur += line[:-1] + " "
            continue
        cur += line
        words = shlex.split(cur, comments=True)
        cur = ""
        if words:
            out.append(shlex.join(words))
    assert not cur.strip(), f"dangling continuation: {cur!r}"
    return out


# ---------------------------------------------------------------------------------------------
# running


def _subcommand_of_module() -> dict[str, str]:
    from torchrl_maf.cli import SUBCOMMANDS

    return {module: name for name, (module, _) in SUBCOMMANDS.items()}


def command_key(words: list[str]) -> str | None:
    """``train``, ``bench env``... for a ``torchrl-maf`` or ``python -m`` command line."""
    if words[0] == "torchrl-maf" and len(words) > 1:
        name = words[1]
    elif words[:2] == ["python", "-m"] and len(words) > 2:
        name = _subcommand_of_module().get(words[2])
    else:
        return None
    if name == "bench":
        rest = words[2:] if words[0] == "torchrl-maf" else words[3:]
        return f"bench {rest[0]}" if rest else "bench"
    return name


def resolve_placeholders(words: list[str], cwd: Path) -> list[str]:
    """``runs/iddpg_maf/<stamp>/checkpoint.pt`` -> the newest match made by earlier lines."""
    out = []
    for w in words:
        if re.search(r"<[^<>/]+>", w):
            # a prefix such as ``resume=`` or ``policy:`` stays as it is
            prefix, path = re.match(r"^([\w.+-]+[=:])?(.*)$", w).groups()
            pattern = re.sub(r"<[^<>/]+>", "*", path)
            found = sorted(glob.glob(str(cwd / pattern)), key=os.path.getmtime)
            assert found, f"{w!r}: no earlier command made anything matching {pattern!r}"
            w = (prefix or "") + os.path.relpath(found[-1], cwd)
        out.append(w)
    return out


@contextlib.contextmanager
def _argv(argv: list[str]):
    old = sys.argv
    sys.argv = list(argv)
    try:
        yield
    finally:
        sys.argv = old


def _exit_code(fn) -> int:
    from hydra.core.global_hydra import GlobalHydra

    try:
        rc = fn()
    except SystemExit as stop:
        rc = stop.code
    finally:  # a recipe that stopped half-way leaves no hydra state to the next command
        GlobalHydra.instance().clear()
    if isinstance(rc, str):  # sys.exit("message")
        print(rc, file=sys.stderr)
        return 1
    return int(rc or 0)


def run_command(cmd: str, cwd: Path, *, small: bool = True) -> int:
    """Run one documented command line in-process, the way its console entry point would."""
    assert "docs/results" not in cmd, f"{cmd!r}: a docs command must not touch docs/results"
    if small:
        for pattern, repl in COMMAND_SUBS:
            cmd = re.sub(pattern, repl, cmd)
    words = shlex.split(cmd)
    key = command_key(words)
    words = resolve_placeholders(words, cwd) + (SMALL.get(key, []) if small else [])
    print(f"$ {shlex.join(words)}", flush=True)
    if words[0] == "torchrl-maf":
        from torchrl_maf.cli import main

        return _exit_code(lambda: main(words[1:]))
    if words[:2] == ["python", "-m"]:
        with _argv([words[2], *words[3:]]):
            return _exit_code(lambda: runpy.run_module(words[2], run_name="__main__"))
    if words[0] == "python" and words[1].endswith(".py"):
        script = str(ROOT / words[1])  # scripts are named from the repository root
        with _argv([script, *words[2:]]):
            return _exit_code(lambda: runpy.run_path(script, run_name="__main__"))
    raise AssertionError(f"{cmd!r}: not a command this test can run; mark the block")


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    """A fresh folder holding the docs' named files, as the working directory."""
    for name, text in FILES.items():
        (tmp_path / name).write_text(text)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.setenv("WANDB_SILENT", "true")
    return tmp_path


def _param(block: Block):
    marks = []
    if "slow" in block.markers:
        marks.append(pytest.mark.slow)
    if "needs" in block.markers:
        mod = block.markers["needs"]
        missing = importlib.util.find_spec(mod) is None
        marks.append(pytest.mark.skipif(missing, reason=f"needs the optional module {mod!r}"))
    return pytest.param(block, id=block.id, marks=marks)


RUNNABLE = [b for b in ALL_BLOCKS if "skip" not in b.markers and "commands" not in b.markers]
RUNNABLE = [b for b in RUNNABLE if b.lang != "text"]


@pytest.mark.parametrize("block", [_param(b) for b in RUNNABLE])
def test_doc_block_runs(block, workdir):
    if block.lang == "python":
        src = block.text
        for pattern, repl in PY_SMALL:
            src = re.sub(pattern, repl, src)
        code = compile(src, block.id, "exec")
        exec(code, {"__name__": "__main__", "__file__": block.id})
    elif block.lang == "bash":
        cmds = commands(block.text)
        assert cmds, f"{block.id}: a bash block without a command"
        for cmd in cmds:
            rc = run_command(cmd, workdir)
            assert rc == 0, f"{block.id}: {cmd!r} exited with status {rc}"
    elif block.lang == "yaml":
        from storm_airspace import load_scenario

        from torchrl_maf.envs import StormAirspaceEnv

        path = workdir / "block.yaml"
        path.write_text(block.text)
        scenario = load_scenario(path)
        env = StormAirspaceEnv(scenario=str(path))
        td = env.reset()
        assert td["agents", "observation"].shape[-2] == scenario.n_aircraft
    else:
        raise AssertionError(
            f"{block.id}: code block language {block.lang!r}; use one of {sorted(LANGS)} "
            "or mark it <!-- docs-test: skip (reason) -->"
        )


def test_every_block_is_accounted_for():
    """Skips carry a reason, markers are known, and something of every kind runs."""
    known = {"skip", "slow", "file", "commands", "needs"}
    for b in ALL_BLOCKS:
        assert set(b.markers) <= known, f"{b.id}: unknown marker {set(b.markers) - known}"
        for kind in ("skip", "slow"):
            if kind in b.markers:
                assert re.fullmatch(r"\(.{8,}\)", b.markers[kind]), (
                    f"{b.id}: `docs-test: {kind}` needs a reason in parentheses"
                )
    skipped = [b.id for b in ALL_BLOCKS if "skip" in b.markers]
    assert len(skipped) <= 6, f"the list of skipped blocks grew: {skipped}"
    langs = {b.lang for b in RUNNABLE}
    assert {"python", "bash", "yaml"} <= langs
    assert "my_case.yaml" in FILES
    for page in PAGES:  # an indented code block is not run: commands belong in fences
        fenced = False
        for n, line in enumerate(page.read_text().splitlines(), 1):
            fenced ^= bool(FENCE.match(line))
            if not fenced and re.match(r"^ {4,}(torchrl-maf|python|pip|git) ", line):
                raise AssertionError(f"{page.relative_to(ROOT)}:{n}: fence this command")


def test_links_resolve_inside_the_repository():
    """Relative links of the pages point at files of this repository (nothing outside it)."""
    for page in PAGES:
        text = page.read_text()
        assert "../shared" not in text and "shared/design" not in text, page
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"^(https?:|mailto:|#)", target):
                continue
            path = (page.parent / target.split("#")[0]).resolve()
            assert path.is_relative_to(ROOT), f"{page.name}: {target} is outside the repo"
            assert path.exists(), f"{page.name}: {target} does not exist"


def test_config_table_lists_every_field():
    """docs/environment.md's configuration table has every AirspaceConfig field, with its
    default."""
    import dataclasses

    from storm_airspace import AirspaceConfig

    page = ROOT / "docs" / "environment.md"
    rows = _table_rows(page, "## Configuration")
    documented = {r[0].strip("`"): r[1] for r in rows}
    fields = {f.name: f.default for f in dataclasses.fields(AirspaceConfig)}
    assert list(documented) == list(fields), "the table's fields differ from AirspaceConfig's"
    for name, default in fields.items():
        cell = documented[name]
        if isinstance(default, tuple):
            assert [float(x) for x in re.findall(r"-?[\d.]+", cell)] == list(default), name
        elif isinstance(default, bool) or default is None:
            assert cell == str(default), name
        elif isinstance(default, str):
            assert cell.strip('"`') == default, name
        else:  # a number, or a fraction such as 1/3
            num, _, den = cell.partition("/")
            assert float(num) / float(den or 1) == pytest.approx(default), name


def _table_rows(page: Path, anchor: str) -> list[tuple[str, ...]]:
    """The cells of the Markdown table right after the line containing ``anchor``."""
    lines = page.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if anchor in line)
    rows = []
    for line in lines[start + 1 :]:
        if not line.startswith("|"):
            if rows:
                break
            continue
        cells = tuple(c.strip() for c in line.strip().strip("|").split("|"))
        if not set(cells[0]) <= set("-: "):
            rows.append(cells)
    return rows[1:]  # without the header


def test_example_scenario_numbers(workdir):
    """The reach / LOS table of the example scenario in docs/evaluation.md is what its
    command (run at its full size) gives."""
    import json

    page = ROOT / "docs" / "evaluation.md"
    (block,) = [b for b in ALL_BLOCKS if b.page == page and "--scenario my_case.yaml" in b.text]
    (cmd,) = commands(block.text)
    assert run_command(cmd, workdir, small=False) == 0
    out = workdir / shlex.split(cmd)[shlex.split(cmd).index("--out") + 1]
    pct = lambda r: f"{100 * r:.1f} %"  # noqa: E731
    measured = set()
    for path in sorted(out.glob("*.json")):
        d = json.loads(path.read_text())
        r, c = d["rates"], d["counts"]
        measured.add(
            (
                f"`{d['method']}`",
                f"{d['sigma']:g}",
                pct(r["reached"]["rate"]),
                pct(r["aircraft_los"]["rate"]),
                pct(r["storm_los"]["rate"]),
                f"{c['left_airspace']} / {c['timeout']}",
            )
        )
    documented = set(_table_rows(page, "test_example_scenario_numbers"))
    assert documented == measured, (
        f"docs/evaluation.md's example-scenario table is stale; measured:\n{sorted(measured)}"
    )


def test_readme_command_list_matches_the_cli():
    from torchrl_maf.bench import BENCHES
    from torchrl_maf.cli import SUBCOMMANDS

    (block,) = [b for b in ALL_BLOCKS if "commands" in b.markers]
    assert block.page.name == "README.md"
    listed = [line.split()[1] for line in block.text.splitlines() if line.strip()]
    assert listed == list(SUBCOMMANDS), "README's command list differs from torchrl_maf.cli"
    bench = [line for line in block.text.splitlines() if line.split()[1:2] == ["bench"]]
    names = re.search(r"\b(\w+(?:\|\w+)+)\b", bench[0]).group(1).split("|")
    assert sorted(names) == sorted(BENCHES), "README's bench names differ from torchrl_maf.bench"


def test_every_listed_command_takes_help(workdir, capsys):
    """The README: "Each takes `--help` (`torchrl-maf bench NAME --help` for a benchmark)"."""
    from torchrl_maf.bench import BENCHES
    from torchrl_maf.cli import SUBCOMMANDS

    for name in SUBCOMMANDS:
        for argv in [[name, b] for b in BENCHES] if name == "bench" else [[name]]:
            cmd = shlex.join(["torchrl-maf", *argv, "--help"])
            assert run_command(cmd, workdir, small=False) == 0, cmd
            out = capsys.readouterr().out.lower()
            assert "usage:" in out or "powered by hydra" in out, cmd


# ---------------------------------------------------------------------------------------------
# doctests


def _modules(package: str) -> list[str]:
    pkg = importlib.import_module(package)
    return [package] + [m.name for m in pkgutil.walk_packages(pkg.__path__, f"{package}.")]


DOCTEST_PACKAGES = ("torchrl_maf", "storm_airspace", "torchrl_maf_recipes")


def test_docstring_examples(tmp_path, monkeypatch):
    """Every docstring example of the three packages passes (``doctest``, like
    ``pytest --doctest-modules``), and they are not silently skipped."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    attempted, failures = 0, []
    for name in [m for p in DOCTEST_PACKAGES for m in _modules(p)]:
        module = importlib.import_module(name)
        res = doctest.testmod(module, report=False)
        attempted += res.attempted
        if res.failed:
            failures.append(f"{name}: {res.failed} of {res.attempted} failed")
    assert not failures, "doctest failures (run with -s to see them):\n" + "\n".join(failures)
    assert attempted >= MIN_DOCTEST_EXAMPLES, f"only {attempted} docstring examples ran"

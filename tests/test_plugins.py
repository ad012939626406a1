"""A user's own filter, named on the CLI: ``torchrl-maf --import MODULE`` trains with it and
evaluates what it trained, and a broken module is a one-line error."""

from __future__ import annotations

import sys

from conftest import TINY_TRAIN

from torchrl_maf import cli
from torchrl_maf.filters import FILTERS

PARTS = """
from torchrl_maf.filters import ProjectionFilter, register_filter


def wide_projection(*, config, margin_deg: float = 6.0, escape: bool = True):
    return ProjectionFilter(config=config, margin_deg=margin_deg, escape=escape)


register_filter("wide_projection", wide_projection, overwrite=True)
"""


def test_a_registered_filter_trains_and_evaluates_from_the_cli(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "my_parts.py").write_text(PARTS)
    monkeypatch.setattr(sys, "path", list(sys.path))
    try:
        run = tmp_path / "run"
        args = ["train", "filter=wide_projection", f"run_dir={run}", *TINY_TRAIN]
        assert cli.main(["--import", "my_parts", *args]) == 0
        out = tmp_path / "eval"
        ev = ["evaluate", "--methods", f"policy:{run}", "--presets", "paper-n4", "--runs", "2"]
        # without the module the filter is unknown: a one-line error, not a traceback
        FILTERS.pop("wide_projection")
        sys.modules.pop("my_parts")  # as a fresh process would be
        capsys.readouterr()
        assert cli.main([*ev, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert "wide_projection" in err and len(err.strip().splitlines()) == 1, err
        assert cli.main(["--import=my_parts", *ev, "--out", str(out)]) == 0
        assert len(list(out.glob("*.json"))) == 1
    finally:
        FILTERS.pop("wide_projection", None)
        sys.modules.pop("my_parts", None)


def test_a_broken_module_is_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "bad_parts.py").write_text("raise RuntimeError('no good\\nsecond line')\n")
    monkeypatch.setattr(sys, "path", list(sys.path))
    assert cli.main(["--import", "bad_parts", "evaluate"]) == 2
    err = capsys.readouterr().err
    assert err.strip() == ("torchrl-maf: --import 'bad_parts' failed: RuntimeError: no good"), err
    assert cli.main(["--import"]) == 2
    assert cli.main(["--import", "bad_parts"]) == 2
    sys.modules.pop("bad_parts", None)

"""`granmri examples DIR`: a complete copy of the bundled examples, or nothing."""

from __future__ import annotations

import shutil

import pytest
from conftest import EXAMPLES, digest

from granmri_core.cli import main
from granmri_core.examples import bundled_examples


def _files(root):
    return {str(p.relative_to(root)): digest(p) for p in root.rglob("*")
            if p.is_file() and "__pycache__" not in p.parts}


def test_source_tree_examples_are_the_bundled_ones():
    assert bundled_examples() == EXAMPLES


def test_writes_a_byte_identical_copy_into_a_new_or_empty_folder(tmp_path, capsys):
    assert main(["examples", str(tmp_path / "ex")]) == 0
    assert _files(tmp_path / "ex") == _files(EXAMPLES)
    assert "granmri process" in capsys.readouterr().out
    (tmp_path / "empty").mkdir()
    assert main(["examples", str(tmp_path / "empty")]) == 0
    assert (tmp_path / "empty" / "d060_U41_mu05" / "experiment.h5").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "ex"]  # no temporary left


@pytest.mark.parametrize("target, match", [("full", "new or empty folder"),
                                           ("file.txt", "new or empty folder"),
                                           ("missing/ex", "existing directory")])
def test_refuses_to_overwrite_in_one_line(tmp_path, capsys, target, match):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "mine.csv").write_text("keep\n")
    (tmp_path / "file.txt").write_text("keep\n")
    before = _files(tmp_path)
    assert main(["examples", str(tmp_path / target)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and match in err
    assert _files(tmp_path) == before


def test_an_interrupted_copy_leaves_nothing(tmp_path, monkeypatch):
    real, calls = shutil.copy2, []

    def interrupted(src, dst, **kwargs):
        calls.append(src)
        if len(calls) == 5:
            raise KeyboardInterrupt
        return real(src, dst, **kwargs)

    monkeypatch.setattr(shutil, "copy2", interrupted)
    assert main(["examples", str(tmp_path / "ex")]) == 130
    assert list(tmp_path.iterdir()) == []

"""The pieces every command writes and prints through (embrl/safe_io.py)."""

import os

import pytest

from embrl import safe_io
from embrl.errors import InputError
from embrl.safe_io import atomic_write, printable, safe_join, staged_dir


def test_printable_escapes_terminal_controls_and_lone_surrogates():
    assert printable("a\x1b]0;pwned\x07b\x9bc") == "a\\x1b]0;pwned\\x07b\\x9bc"
    assert printable("x\ud800y") == "x\\ud800y"
    assert printable("two\nlines") == "two\\nlines" and printable("two\nlines", keep_newlines=True) == "two\nlines"
    assert printable("Küche, 厨房") == "Küche, 厨房"  # printable text is left alone


def test_atomic_write_replaces_a_planted_link_instead_of_writing_through_it(tmp_path):
    outside = tmp_path / "outside.txt"
    outside.write_text("keep")
    os.symlink(outside, tmp_path / "out.json")
    atomic_write(str(tmp_path / "out.json"), "new")
    assert outside.read_text() == "keep" and not os.path.islink(tmp_path / "out.json")
    assert (tmp_path / "out.json").read_text() == "new" and sorted(os.listdir(tmp_path)) == ["out.json", "outside.txt"]


def _old(out):
    out.mkdir()
    (out / "a.txt").write_text("old")


@pytest.mark.parametrize("fail_at", [1, 2])  # the first rename (old aside) or the second (new in)
def test_staged_dir_interrupted_between_its_renames_keeps_the_old_output(tmp_path, monkeypatch, fail_at):
    out = tmp_path / "out"
    _old(out)
    real, calls = os.replace, []

    def replace(a, b):
        calls.append(a)
        if len(calls) == fail_at:
            raise KeyboardInterrupt
        real(a, b)

    monkeypatch.setattr(safe_io.os, "replace", replace)
    with pytest.raises(KeyboardInterrupt):
        with staged_dir(str(out)) as tmp:
            open(os.path.join(tmp, "b.txt"), "w").write("new")
    monkeypatch.setattr(safe_io.os, "replace", real)
    assert sorted(os.listdir(tmp_path)) == ["out"] and os.listdir(out) == ["a.txt"]  # nothing left beside it


def test_staged_dir_swaps_in_whole_and_drops_every_old_file(tmp_path):
    out = tmp_path / "out"
    _old(out)
    outside = tmp_path / "outside.txt"
    outside.write_text("keep")
    os.symlink(outside, out / "stats.json")  # planted in the old output: discarded with it, its target untouched
    with staged_dir(str(out)) as tmp:
        open(os.path.join(tmp, "b.txt"), "w").write("new")
    assert os.listdir(out) == ["b.txt"] and outside.read_text() == "keep"
    assert sorted(os.listdir(tmp_path)) == ["out", "outside.txt"]
    with pytest.raises(ValueError):
        with staged_dir(str(out)) as tmp:
            raise ValueError("a bad row")
    assert os.listdir(out) == ["b.txt"] and sorted(os.listdir(tmp_path)) == ["out", "outside.txt"]


@pytest.mark.parametrize("part", ["/etc/passwd", "../x", "a/../../x", "a\\..\\x", "", "x\x00"])
def test_safe_join_refuses_paths_that_leave_the_root(part):
    with pytest.raises(InputError, match="must be a relative path inside"):
        safe_join("/data", part, what="image")
    assert safe_join("/data", "a/b.png") == "/data/a/b.png"

"""The argument types of commands/arguments.py, in process (every option uses them)."""

from __future__ import annotations

import argparse

import pytest

from oaworkstation.commands import arguments as A


@pytest.mark.parametrize("text", ["nan", "NaN", "inf", "-inf", "1e400", "", "abc", "0x10"])
def test_non_finite_and_non_numbers_are_refused(text):
    for kind in (A.positive_float, A.non_negative_float, A.finite_float, A.probability):
        with pytest.raises(argparse.ArgumentTypeError):
            kind(text)


def test_ranges_and_their_words():
    assert A.positive_float("1e-9") == 1e-9 and A.non_negative_float("0") == 0.0
    for kind, bad in ((A.positive_float, "0"), (A.positive_float, "-1"), (A.non_negative_float, "-1e-12"),
                      (A.probability, "1.0001"), (A.port, "0"), (A.port, "65536"), (A.positive_int, "0"),
                      (A.seed_int, "-1"), (A.seed_int, str(2**32)), (A.positive_int, "1.5")):
        with pytest.raises(argparse.ArgumentTypeError, match="range|integer"):
            kind(bad)
    assert A.port("65535") == 65535 and A.seed_int(str(2**32 - 1)) == 2**32 - 1
    open_range = A.number_in(0.0, 180.0, low_open=True, high_open=True, unit="deg")
    assert open_range.describe == "a finite number in (0, 180) deg"
    with pytest.raises(argparse.ArgumentTypeError, match=r"\(0, 180\) deg"):
        open_range("180")


def test_paths(tmp_path):
    f = tmp_path / "f.bin"
    f.write_bytes(b"x")
    assert A.existing_file(str(f)) == f and A.existing_folder(str(tmp_path)) == tmp_path
    with pytest.raises(argparse.ArgumentTypeError, match="is a folder, not a file"):
        A.existing_file(str(tmp_path))
    with pytest.raises(argparse.ArgumentTypeError, match="no such file"):
        A.existing_file(str(tmp_path / "nope"))
    with pytest.raises(argparse.ArgumentTypeError, match="is a file, not a folder"):
        A.existing_folder(str(f))
    with pytest.raises(argparse.ArgumentTypeError, match="is a file"):
        A.output_folder(str(f))
    with pytest.raises(argparse.ArgumentTypeError, match="is a file"):
        A.output_folder(str(f / "below"))
    with pytest.raises(argparse.ArgumentTypeError, match="not writable"):
        A.output_folder("/proc/oaw-test/out")
    assert A.output_folder(str(tmp_path / "new" / "deeper")) == tmp_path / "new" / "deeper"
    assert not (tmp_path / "new").exists()  # checking creates nothing
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.bin"]


def test_one_line_parse_errors(capsys):
    top = argparse.ArgumentParser(prog="oaw")
    p = A.add_command(top.add_subparsers(dest="command"), "thing")
    p.add_subparsers(dest="sub").add_parser("leaf").add_argument("--rate", type=A.positive_float)
    with pytest.raises(SystemExit) as exc:
        top.parse_args(["thing", "leaf", "--rate", "nan"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("oaw thing leaf: error: argument --rate:")


def test_staged_output_leaves_nothing_on_failure(tmp_path):
    out = tmp_path / "result"
    with pytest.raises(RuntimeError):
        with A.staged_output(out) as stage:
            (stage / "half.txt").write_text("half")
            raise RuntimeError("bug")
    assert list(tmp_path.iterdir()) == []
    with A.staged_output(out) as stage:
        (stage / "whole.txt").write_text("whole")
    assert (out / "whole.txt").read_text() == "whole" and sorted(p.name for p in tmp_path.iterdir()) == ["result"]
    with pytest.raises(A.UsageError, match="not empty"):
        with A.staged_output(out):
            pass
    with A.staged_output(out, replace=True) as stage:
        (stage / "new.txt").write_text("new")
    assert sorted(p.name for p in out.iterdir()) == ["new.txt"] and len(list(tmp_path.iterdir())) == 1

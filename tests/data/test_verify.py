"""The dataset check, as ``python -m bev360.data verify`` runs it: a valid set passes, each kind of damage is named."""

from __future__ import annotations

from pathlib import Path

from bev360.data import layout
from bev360.data.__main__ import main


def test_verify_ok(small_set: Path, capsys):
    assert main(["verify", str(small_set)]) == 0
    out = capsys.readouterr().out
    assert "OK" in out and "train 3, val 1" in out and "all match" in out
    assert "ouster_points  absent" in out


def test_verify_catches_a_deleted_frame(copy_of: Path, capsys):
    victim = layout.Layout(copy_of).label_path(layout.stem(1))
    victim.unlink()
    assert main(["verify", str(copy_of)]) == 1
    out = capsys.readouterr().out
    assert "FAILED" in out and str(victim) in out and "have no labels file" in out


def test_verify_catches_a_timestamp_count_mismatch(copy_of: Path, capsys):
    ts = layout.Layout(copy_of).timestamps_path("oxts")
    ts.write_text(ts.read_text() + "2023-06-13 10:00:09.000000000\n")
    assert main(["verify", str(copy_of), "--no-md5"]) == 1
    out = capsys.readouterr().out
    assert "timestamps.txt line counts disagree" in out and "oxts: 5" in out and "image: 4" in out


def test_verify_catches_a_changed_file_and_a_bad_split(copy_of: Path, capsys):
    tree = layout.Layout(copy_of)
    tree.oxts_path(layout.stem(0)).write_text("54.0 -1.0 10.0 0.0 0.0 0.0\n")
    layout.write_split(tree.split_path(), [0, 2], [1, 3])
    assert main(["verify", str(copy_of)]) == 1
    out = capsys.readouterr().out
    assert "oxts/data/0000000000.txt" in out and "changed" in out
    assert "not one contiguous block" in out


def test_verify_missing_root(tmp_path: Path, capsys):
    assert main(["verify", str(tmp_path / "nowhere")]) == 1
    assert "does not exist" in capsys.readouterr().out


def test_verify_lists_unknown_class_names_with_counts(copy_of: Path, capsys):
    tree = layout.Layout(copy_of)
    for k, extra in ((0, ["car", "Van"]), (2, ["car"])):
        path = tree.label_path(layout.stem(k))
        lines = [f"{name} 1.5 1.8 4.5 {10 + n} -5 -0.4 0.25" for n, name in enumerate(extra)]
        path.write_text(path.read_text() + "".join(line + "\n" for line in lines))
    assert main(["verify", str(copy_of), "--no-md5"]) == 0  # a note: the reference ignores them too
    out = capsys.readouterr().out
    assert "OK" in out and "objects in 4 readable files" in out and "Car " in out and "→ vehicle" in out
    assert "3 objects have a class the class map does not list" in out
    assert "Van: 1, car: 2 (did you mean Car?)" in out
    assert (
        main(["verify", str(copy_of), "--no-md5", "--class-map", "car=vehicle", "--class-map", "Van="]) == 0
    )
    out = capsys.readouterr().out
    assert "car 2 → vehicle" in out and "Van 1 → ignored" in out and "does not list" not in out
    assert main(["verify", str(copy_of), "--no-md5", "--class-map", "car"]) == 2  # bad option: exit 2
    assert "expected NAME=GROUP" in capsys.readouterr().err


def test_verify_names_each_implausible_label_line(copy_of: Path, capsys):
    tree = layout.Layout(copy_of)
    bad = {1: "Car 1.5 -1.8 4.5 10 -5 -0.4 0.25", 3: "Car 1.5 1.8 1e12 10 -5 -0.4 0.25"}
    for k, line in bad.items():
        path = tree.label_path(layout.stem(k))
        path.write_text(path.read_text() + line + "\n")
    assert main(["verify", str(copy_of), "--no-md5"]) == 1
    out = capsys.readouterr().out
    assert "FAILED: 2 problem(s)" in out
    for k in bad:
        path = tree.label_path(layout.stem(k))
        n_lines = len(path.read_text().splitlines())
        assert f"{path}, line {n_lines}: size" in out
    assert "w = -1.8 m must be > 0" in out and "exceeds the limit of 30 m" in out

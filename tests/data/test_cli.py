"""``python -m bev360.data``: synth, verify (catches broken sets), show and download wiring."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

from bev360.data import layout
from bev360.data import synthetic as S
from bev360.data.__main__ import main

SMALL = (160, 320)


@pytest.fixture(scope="module")
def small_set(tmp_path_factory) -> Path:
    return S.generate(tmp_path_factory.mktemp("cli") / "set", 4, seed=2, image_size=SMALL, progress=False)


@pytest.fixture()
def copy_of(small_set: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(small_set, tmp_path / "copy"))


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


def test_show_writes_frame_above_bev_panel(tmp_path: Path, capsys):
    root = S.generate(tmp_path / "full", 2, seed=0, progress=False)
    out = tmp_path / "pics" / "show.png"
    assert main(["show", str(root), "--index", "1", "--out", str(out)]) == 0
    img = cv2.imread(str(out))
    # 640-px frame, 6-px gap, 26-px titles above 400-px (2× 200-cell) BEV tiles; as wide as the frame.
    assert img.shape == (640 + 6 + 26 + 400, 1280, 3)
    assert "0000000001" in capsys.readouterr().out
    assert main(["show", str(root), "--index", "7", "--out", str(out)]) == 1
    assert "out of range" in capsys.readouterr().err


def test_synth_if_missing_is_a_no_op_on_a_complete_set(small_set: Path, capsys):
    md5 = layout.Layout(small_set).md5_path()
    stamp = md5.stat().st_mtime_ns
    assert (
        main(
            [
                "synth",
                "--out",
                str(small_set),
                "--frames",
                "4",
                "--seed",
                "2",
                "--height",
                "160",
                "--if-missing",
            ]
        )
        == 0
    )
    assert "nothing to do" in capsys.readouterr().out
    assert md5.stat().st_mtime_ns == stamp


def test_synth_into_a_relative_folder(tmp_path: Path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["synth", "--out", "rel/set", "--frames", "2", "--height", "160", "--quiet"]) == 0
    assert "2 synthetic frames ready" in capsys.readouterr().out
    assert main(["verify", "rel/set"]) == 0


def test_synth_errors_are_reported_with_exit_1(small_set: Path, capsys):
    assert main(["synth", "--out", str(small_set), "--frames", "4", "--seed", "9", "--height", "160"]) == 1
    assert "seed=9" in capsys.readouterr().err


def test_download_calls_download_then_verify(monkeypatch, small_set: Path, capsys):
    import bev360.data.download as download_module

    calls = []

    def fake_download(version, out, token=None):
        calls.append((version, out, token))
        return small_set

    monkeypatch.setattr(download_module, "download", fake_download)
    assert main(["download", "--version", "initial", "--out", "somewhere", "--token", "T"]) == 0
    assert calls == [("initial", "somewhere", "T")]
    assert "OK" in capsys.readouterr().out


def test_module_entry_point_runs(small_set: Path):
    proc = subprocess.run([sys.executable, "-m", "bev360.data", "verify", str(small_set), "--no-md5"],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "OK" in proc.stdout

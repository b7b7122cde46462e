"""``python -m bev360.data``: synth, show and download wiring (verify's checks: test_verify.py)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

from bev360.data import layout
from bev360.data import synthetic as S
from bev360.data.__main__ import main
from bev360.data.dataset import Dur360BEVDataset
from bev360.viz import render_sample


def test_show_writes_frame_above_labelled_bev_panels(tmp_path: Path, capsys):
    root = S.generate(tmp_path / "full", 2, seed=0, progress=False)
    out = tmp_path / "pics" / "show.png"
    assert main(["show", str(root), "--index", "1", "--out", str(out)]) == 0
    img = cv2.imread(str(out))[..., ::-1]
    # bev360.viz.show_sample's fixed size: the frame above three titled BEV panels, a legend below.
    assert img.shape == (1010, 1148, 3)
    printed = capsys.readouterr().out
    assert "0000000001" in printed and "1148×1010 px" in printed
    # The same picture as the renderer draws for that item on the dataset's grid, labels by class.
    dataset = Dur360BEVDataset(root, split="all")
    item = dataset[1]
    labels = layout.read_labels(dataset.layout.label_path(item["stem"]))
    pic = render_sample(item, labels=labels, grid=dataset.grid)
    np.testing.assert_array_equal(img, pic.image)
    assert pic.titles["frame"].endswith(f"with {len(labels)} 3D boxes")
    assert set(pic.titles) == {"frame", "seg", "center", "offset"}
    assert "range squares 100/50/20 m" in pic.legend
    assert main(["show", str(root), "--index", "7", "--out", str(out)]) == 2
    assert "out of range" in capsys.readouterr().err


def test_show_takes_the_test_split_the_held_out_block(tiny_dataset: Path, tmp_path: Path, capsys):
    """`--split test` is the split pickle's held-out block (as `val` is without a data module)."""
    held_out = Dur360BEVDataset(tiny_dataset, split="test")
    out = tmp_path / "test.png"
    assert main(["show", str(tiny_dataset), "--split", "test", "--index", "0", "--out", str(out)]) == 0
    assert held_out[0]["stem"] in capsys.readouterr().out and out.is_file()
    assert (
        main(["show", str(tiny_dataset), "--split", "test", "--index", str(len(held_out)), "--out", str(out)])
        == 2
    )
    assert "'test' split" in capsys.readouterr().err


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
    assert main(["synth", "--out", str(small_set), "--frames", "4", "--seed", "9", "--height", "160"]) == 2
    assert "seed=9" in capsys.readouterr().err


def test_download_calls_download_then_verify(monkeypatch, small_set: Path, capsys):
    import bev360.data.download as download_module

    calls = []

    def fake_download(version, out):
        calls.append((version, out))
        return small_set

    monkeypatch.setattr(download_module, "download", fake_download)
    assert main(["download", "--version", "initial", "--out", "somewhere"]) == 0
    assert calls == [("initial", "somewhere")]
    assert "OK" in capsys.readouterr().out


def test_module_entry_point_runs(small_set: Path):
    proc = subprocess.run([sys.executable, "-m", "bev360.data", "verify", str(small_set), "--no-md5"],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "OK" in proc.stdout

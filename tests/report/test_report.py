"""The IoU-per-range report package: reading runs and trials, Table II/III, the figures, the page, the CLI, a
real browser."""

from __future__ import annotations

import base64
import fnmatch
import html
import json
import re
import shutil
import statistics
import subprocess
import sys
import warnings
from html.parser import HTMLParser
from importlib import resources
from pathlib import Path

import cv2
import numpy as np
import pytest

from bev360 import report as R
from bev360.record import RunRecord, write_record
from bev360.report.__main__ import main
from helpers import report_fixtures as fx
from helpers.ci import missing_program, require_module, run_test_node

REPO = Path(__file__).resolve().parents[2]


def _run(tmp: Path, **fields) -> dict:
    """A minimal valid metrics record, as collect_runs returns it."""
    base = {
        "iou_100": 0.3,
        "iou_50": 0.4,
        "iou_20": 0.5,
        "params_m": 8.4,
        "sampler": "dense",
        "backbone": "r18",
        "loss": "focal",
    }
    base.update(fields)
    return base


def _write(path: Path, payload) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(payload if isinstance(payload, str) else json.dumps(payload))
    return path


# ------------------------------------------------------------------------------------------- collecting


def test_collect_runs_reads_every_valid_file_and_lists_bad_ones(tmp_path):
    fake = fx.write_runs(tmp_path / "logs")
    issues: list[dict] = []
    with pytest.warns(R.ReportWarning) as caught:
        runs = R.collect_runs(tmp_path / "logs", issues)
    assert sorted(r["source"] for r in runs) == sorted(str(p) for p in fake.valid)
    assert {i["path"] for i in issues} == {str(p) for p in fake.bad}
    for issue in issues:
        assert fake.bad[Path(issue["path"])].split()[-1] in issue["reason"]
        assert issue["kind"] == "skipped"
    # Each warning names its file, so a log alone says what to fix.
    assert {str(w.message).split(": ")[0] for w in caught} == {str(p) for p in fake.bad}
    by_source = {r["source"]: r for r in runs}
    for path, written in zip(fake.valid, fake.metrics):
        got = by_source[str(path)]
        for key in ("iou_100", "iou_50", "iou_20", "gamma", "seed", "sampler", "backbone"):
            assert got[key] == written[key]


def test_relative_and_absolute_pictures_are_resolved(tmp_path):
    fake = fx.write_runs(tmp_path, bad=False, pictures=2)
    runs = {r["source"]: r for r in R.collect_runs(tmp_path)}
    for path in fake.valid[:2]:
        assert runs[str(path)]["bev_picture"] == str((path.parent / "bev_val.png").resolve())
    assert all(runs[str(p)]["bev_picture"] is None for p in fake.valid[2:])


def test_collect_runs_takes_files_and_rejects_missing_paths(tmp_path):
    f = _write(tmp_path / "one" / "metrics.json", _run(tmp_path))
    runs = R.collect_runs([f, tmp_path / "one"])  # the same file twice counts once
    assert len(runs) == 1
    with pytest.raises(FileNotFoundError, match="nowhere"):
        R.collect_runs(tmp_path / "nowhere")


@pytest.mark.parametrize(
    ("fields", "key"),
    [
        ({"iou_100": True}, "iou_100"),
        ({"iou_50": 1.5}, "iou_50"),
        ({"iou_20": float("nan")}, "iou_20"),
        ({"gamma": "2"}, "gamma"),
        ({"gamma": -1.0}, "gamma"),
        ({"params_m": 0.0}, "params_m"),
        ({"seed": 1.5}, "seed"),
        ({"sampler": 3}, "sampler"),
        ({"iou_100": None, "iou_50": None, "iou_20": None}, "iou_100"),
    ],
)
def test_invalid_values_skip_the_file_naming_the_key(tmp_path, fields, key):
    f = _write(tmp_path / "run" / "metrics.json", json.dumps(_run(tmp_path, **fields)))  # NaN → bare NaN
    issues: list[dict] = []
    with pytest.warns(R.ReportWarning, match=re.escape(str(f))):
        assert R.collect_runs(tmp_path, issues) == []
    assert key in issues[0]["reason"]


def test_optional_keys_may_be_missing(tmp_path):
    _write(tmp_path / "r" / "metrics.json", {"iou_100": 0.25, "seed": 3.0})
    (run,) = R.collect_runs(tmp_path)
    assert run["seed"] == 3 and isinstance(run["seed"], int)
    assert run.get("eff_score") is None  # no params_m: nothing to divide by
    table = R.gamma_table([run])
    assert table.gammas == ["?"]
    cell = table.cell("?", table.configs[0], "iou_100")
    assert cell is not None and cell.mean == 0.25 and table.cell("?", table.configs[0], "iou_50") is None
    assert R.efficiency_table([run])[0]["eff_score"] is None
    page = R.render_html([run], [], tmp_path / "out.html").read_text()
    assert 'data-gamma="?"' in page


def test_train_entry_point_summary_shape_is_read(tmp_path):
    # What bev360.train writes: nested per-stage dicts, output_dir instead of run_dir, extra provenance keys.
    summary = _run(
        tmp_path, stage="val", gamma=2.0, seed=7, steps=50, compat="clean", experiment="quickstart"
    )
    summary.update(
        val={"iou_100": 0.3, "loss": 1.2},
        test={},
        output_dir=str(tmp_path / "run"),
        checkpoint=None,
        neck="AGPNeck",
    )
    f = _write(tmp_path / "run" / "metrics.json", summary)
    (run,) = R.collect_runs(tmp_path)
    assert run["run_dir"] == str(f.parent) and run["val"] == {"iou_100": 0.3, "loss": 1.2}
    assert R.gamma_table([run]).gammas == [2.0]


def test_eff_score_is_filled_in_and_a_wrong_one_corrected(tmp_path):
    from bev360.metrics import eff_score

    _write(tmp_path / "a" / "metrics.json", _run(tmp_path, eff_score=None))
    _write(tmp_path / "b" / "metrics.json", _run(tmp_path, iou_100=0.4, eff_score=99.0))
    issues: list[dict] = []
    with pytest.warns(R.ReportWarning, match="eff_score"):
        a, b = R.collect_runs(tmp_path, issues)
    assert a["eff_score"] == pytest.approx(eff_score(0.3, 8.4))
    assert b["eff_score"] == pytest.approx(eff_score(0.4, 8.4))
    assert [i["kind"] for i in issues] == ["corrected"]
    for iou, params in ((0.0, 1.0), (0.326, 8.40), (1.0, 42.05)):
        assert R.efficiency(iou, params) == pytest.approx(eff_score(iou, params))


# --------------------------------------------------------------------------------------------- tables


def test_gamma_table_mean_and_std_over_seeds():
    runs = [
        _run(None, gamma=1.0, seed=0, iou_100=0.30, iou_50=0.41),
        _run(None, gamma=1.0, seed=1, iou_100=0.34, iou_50=0.45),
        _run(None, gamma=1.0, seed=2, iou_100=0.35, iou_50=0.40),
        _run(None, gamma=2.0, seed=0, iou_100=0.31),
        _run(None, gamma=0.0, seed=0, iou_100=0.20),
        _run(None, loss="bce", gamma=2.0, seed=0, iou_100=0.28),
    ]
    table = R.gamma_table(runs)
    assert table.gammas == [0.0, 1.0, 2.0, "loss=bce"]  # another loss: a row of its own, whatever its γ
    (config,) = table.configs
    cell = table.cell(1.0, config, "iou_100")
    assert cell.n == 3
    assert cell.mean == pytest.approx(statistics.fmean([0.30, 0.34, 0.35]))
    assert cell.std == pytest.approx(statistics.stdev([0.30, 0.34, 0.35]))
    assert table.cell(2.0, config, "iou_100").std is None
    assert table.cell("loss=bce", config, "iou_100").mean == pytest.approx(0.28)
    assert table.seeds[(1.0, config)] == [0, 1, 2]
    rows = table.rows()
    assert [r["γ"] for r in rows] == ["0", "1", "2", "loss=bce"]
    assert rows[1]["dense · r18 IoU_50"]["mean"] == pytest.approx(statistics.fmean([0.41, 0.45, 0.40]))
    text = table.to_text()
    assert f"{100 * cell.mean:.2f} ± {100 * cell.std:.2f} (n=3)" in text
    assert [line.split()[0] for line in text.splitlines()[2:]] == ["0", "1", "2", "loss=bce"]


def test_every_field_that_differs_is_named_and_null_is_a_value_of_its_own():
    runs = [
        _run(None, sampler="dense", experiment="paper_dense", stage="val", gamma=1.0),
        _run(None, sampler="coarse_fine", experiment="paper_cf", stage="val", gamma=1.0),
        _run(None, sampler="coarse_fine", experiment="paper_cf", stage="test", gamma=1.0, iou_100=0.9),
        _run(None, sampler="coarse_fine", experiment="paper_cf", stage=None, gamma=1.0, iou_100=0.1),
    ]
    table = R.gamma_table(runs)
    # val and test numbers are never averaged together, nor with a run that did not record its stage.
    assert sorted(table.config_labels.values()) == [
        "coarse_fine · r18 · experiment=paper_cf · stage=?",
        "coarse_fine · r18 · experiment=paper_cf · stage=test",
        "coarse_fine · r18 · experiment=paper_cf · stage=val",
        "dense · r18 · experiment=paper_dense · stage=val",
    ]
    assert table.fields == ("sampler", "backbone", "experiment", "stage")
    test_cfg = next(c for c, label in table.config_labels.items() if label.endswith("test"))
    assert table.cell(1.0, test_cfg, "iou_100").mean == pytest.approx(0.9)
    # A field set on no record but one (here a made-up key a newer writer adds) splits and is named too.
    table = R.gamma_table([_run(None, gamma=1.0, seed=0), _run(None, gamma=1.0, seed=1, neck="AGPNeck")])
    assert sorted(table.config_labels.values()) == ["dense · r18 · neck=?", "dense · r18 · neck=AGPNeck"]


# Student t quantiles t(0.975, n − 1) from a printed table, so the tests do not check scipy against itself.
T_975 = {2: 12.7062, 3: 4.3027, 4: 3.1824}


def _interval(values):
    """The 95 % interval of the mean of ``values`` (IoU fractions) as the report prints it, in percent."""
    mean, std = statistics.fmean(values), statistics.stdev(values)
    half = T_975[len(values)] * std / len(values) ** 0.5
    return f"[{100 * (mean - half):.2f}, {100 * (mean + half):.2f}]"


def test_cells_give_the_student_t_95_percent_interval_of_the_mean():
    for values in ([0.30, 0.34], [0.30, 0.34, 0.35], [0.2, 0.25, 0.21, 0.3]):
        cell = R.Cell.of(values)
        n, std = len(values), statistics.stdev(values)
        assert cell.n == n and cell.std == pytest.approx(std)
        assert cell.ci == pytest.approx(T_975[n] * std / n**0.5, rel=1e-4)
        assert cell.interval() == pytest.approx((cell.mean - cell.ci, cell.mean + cell.ci))
        assert cell.interval_percent() == _interval(values)
    single = R.Cell.of([0.3])
    assert single.std is None and single.ci is None and single.interval() is None
    assert single.summary() == "30.00"  # one run: no spread, no interval
    table = R.gamma_table([_run(None, gamma=1.0, seed=s, iou_100=v) for s, v in ((0, 0.30), (1, 0.34))])
    assert f"32.00 ± 2.83 (n=2) {_interval([0.30, 0.34])}" in table.to_text()
    assert table.rows()[0]["dense · r18 IoU_100"]["ci"] == pytest.approx(
        table.cell(1.0, table.configs[0], "iou_100").interval()
    )


def test_val_and_test_sections_are_aggregated_side_by_side_per_grid_point():
    runs = [
        _run(None, gamma=g, seed=s, val={"iou_100": v, "iou_50": v + 0.1}, test={"iou_100": t, "loss": 0.5})
        for g, s, v, t in ((1.0, 0, 0.30, 0.28), (1.0, 1, 0.34, 0.31), (2.0, 0, 0.20, 0.22))
    ]
    runs.append(_run(None, gamma=2.0, seed=1))  # a run without sections (e.g. a trial's attributes alone)
    table = R.gamma_table(runs)
    (config,) = table.configs
    assert table.points() == [(1.0, config), (2.0, config)] and table.seeds[(2.0, config)] == [0, 1]
    val, test = (
        table.stage_cell(1.0, config, "val", "iou_100"),
        table.stage_cell(1.0, config, "test", "iou_100"),
    )
    assert (val.n, val.mean, val.std) == (
        2,
        pytest.approx(0.32),
        pytest.approx(statistics.stdev([0.30, 0.34])),
    )
    assert (test.n, test.mean) == (2, pytest.approx(0.295))
    assert table.stage_cell(1.0, config, "test", "iou_50") is None  # no run's test section has it
    assert table.stage_cell(2.0, config, "val", "iou_100").n == 1
    text = table.stages_text()
    assert "val IoU_100" in text and "test IoU_100" in text
    assert f"32.00 ± 2.83 (n=2) {_interval([0.30, 0.34])}" in text
    assert f"29.50 ± 2.12 (n=2) {_interval([0.28, 0.31])}" in text


def test_efficiency_table_and_best_runs():
    runs = [
        _run(None, sampler="dense", params_m=42.0, gamma=g, seed=s, iou_100=iou)
        for g, s, iou in ((0.0, 0, 0.30), (1.0, 0, 0.40), (1.0, 1, 0.38), (2.0, 0, 0.35))
    ] + [_run(None, sampler="cf", params_m=8.4, gamma=2.0, seed=0, iou_100=0.33)]
    rows = {r["config"]: r for r in R.efficiency_table(runs)}
    dense, cf = "dense · r18 · params_m=42", "cf · r18 · params_m=8.4"
    assert rows[dense]["best_gamma"] == "1"
    assert rows[dense]["iou_100"].mean == pytest.approx(0.39)
    assert rows[dense]["eff_score"] == pytest.approx(100 * 0.39 / 42.0)
    assert rows[cf]["eff_score"] == pytest.approx(100 * 0.33 / 8.4)
    assert rows[dense]["runs"] == 4
    assert [r["iou_100"] for r in R.best_runs(runs, 3)] == [0.40, 0.38, 0.35]


# ----------------------------------------------------------------------------------- comparable runs


@pytest.mark.parametrize(
    ("field", "values", "labels"),
    [
        ("params_m", (6.66, 11.82), ("params_m=11.82", "params_m=6.66")),
        ("image_size", ([64, 128], [320, 640]), ("image_size=320×640", "image_size=64×128")),
        ("data_fingerprint", ("sha256:aa/48", "sha256:bb/480"), ("data_fingerprint=sha256:aa/48",
                                                                  "data_fingerprint=sha256:bb/480")),
        ("epochs", (3, 10), ("epochs=10", "epochs=3")),
        ("epochs", (None, 10), ("epochs=10", "epochs=?")),  # null on one, set on the other: split too
    ],
)  # fmt: skip
def test_records_that_differ_only_in_one_field_are_different_configurations(tmp_path, field, values, labels):
    # Seeds 0, 1 of one value and seed 2 of the other: the same model and γ, so only `field` tells them apart.
    for seed, value in ((0, values[0]), (1, values[0]), (2, values[1])):
        record = _run(tmp_path, gamma=2.0, seed=seed, **{field: value})
        write_record(tmp_path / f"s{seed}" / "metrics.json", RunRecord.from_dict(record))
    runs = R.collect_runs(tmp_path)
    table = R.gamma_table(runs)
    assert sorted(table.config_labels.values()) == [f"dense · r18 · {label}" for label in labels]
    assert sorted(table.seeds.values()) == [[0, 1], [2]]
    assert sorted(row["runs"] for row in R.efficiency_table(runs)) == [1, 2]


def test_an_eval_of_a_checkpoint_is_never_a_seed_of_the_run_that_trained_it(tmp_path):
    # Trained and tested: headline figures from the test stage, as eval's are.
    train = [
        _run(tmp_path, gamma=2.0, seed=s, kind="train", stage="test", run_dir=str(tmp_path / f"t{s}"))
        for s in (0, 1)
    ]
    evals = [fx.eval_of(train[0]), fx.eval_of(train[1], legacy=True)]  # a version-2 eval and a version-1 one
    table = R.gamma_table(train + evals)
    assert sorted(table.config_labels.values()) == ["dense · r18 · kind=eval", "dense · r18 · kind=train"]
    by_label = {label: c for c, label in table.config_labels.items()}
    # The evals are one group of their own, by the seed that trained each checkpoint (not eval's own seed 0).
    assert table.seeds[(2.0, by_label["dense · r18 · kind=eval"])] == [0, 1]
    assert table.seeds[(2.0, by_label["dense · r18 · kind=train"])] == [0, 1]
    assert table.cell(2.0, by_label["dense · r18 · kind=train"], "iou_100").n == 2
    # Without the evals the runs are one configuration with nothing to name beyond the model.
    assert list(R.gamma_table(train).config_labels.values()) == ["dense · r18"]


def test_two_records_with_the_same_seed_warn_and_count_once(tmp_path):
    first = _write(tmp_path / "a" / "metrics.json", _run(tmp_path, gamma=1.0, seed=3, iou_100=0.30))
    again = _write(tmp_path / "b" / "metrics.json", _run(tmp_path, gamma=1.0, seed=3, iou_100=0.34))
    other = _write(tmp_path / "c" / "metrics.json", _run(tmp_path, gamma=1.0, seed=4, iou_100=0.40))
    runs = R.collect_runs(tmp_path)
    with pytest.warns(R.ReportWarning, match=rf"{re.escape(str(again))}: same configuration and seed 3 as "):
        table = R.gamma_table(runs)
    (config,) = table.configs
    assert table.seeds[(1.0, config)] == [3, 4]
    assert table.cell(1.0, config, "iou_100").mean == pytest.approx(
        0.35
    )  # 0.30 and 0.40: the repeat left out
    assert [(d["path"], d["kind"]) for d in table.duplicates] == [(str(again), "duplicate")]
    assert str(first) in table.duplicates[0]["reason"] and str(other) not in table.duplicates[0]["reason"]
    with pytest.warns(R.ReportWarning, match="counted once"):
        assert R.efficiency_table(runs)[0]["runs"] == 2
    # The page builds the table once: one warning, and the repeat listed among the page's issues.
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        page = R.render_html(runs, [], tmp_path / "index.html").read_text()
    assert len([w for w in caught if issubclass(w.category, R.ReportWarning)]) == 1
    assert html.escape(str(again)) in page and "same configuration and seed 3" in page


def test_a_loss_of_a_new_name_gets_its_own_row(tmp_path):
    runs = [
        _run(tmp_path, gamma=2.0, seed=0),
        _run(tmp_path, loss="dice", gamma=2.0, seed=0, iou_100=0.2),
        _run(tmp_path, loss="dice", gamma=2.0, seed=1, iou_100=0.4),
        _run(tmp_path, loss="bce", gamma=0.0, seed=0, iou_100=0.1),
        _run(tmp_path, loss="tversky", gamma=0.5, seed=0, iou_100=0.5),
        _run(tmp_path, loss="tversky", gamma=1.5, seed=0, iou_100=0.6),
    ]
    table = R.gamma_table(runs)
    # γ of the focal loss is the axis; any other loss is named, with its γ where its runs differ in it.
    assert table.gammas == [2.0, "loss=bce", "loss=dice", "loss=tversky γ=0.5", "loss=tversky γ=1.5"]
    (config,) = table.configs
    assert table.cell("loss=dice", config, "iou_100").mean == pytest.approx(0.3)
    assert table.cell(2.0, config, "iou_100").n == 1  # the dice runs at γ = 2 are not in the focal row
    assert "loss=dice" in table.to_text()


def test_a_malformed_record_is_skipped_and_named_and_the_others_reported(tmp_path, capsys):
    fake = fx.write_runs(tmp_path / "logs", gammas=(1.0,), bad=False, pictures=0)
    malformed = fx.write_malformed(tmp_path / "logs")
    issues: list[dict] = []
    with pytest.warns(R.ReportWarning) as caught:
        runs = R.collect_runs(tmp_path / "logs", issues)
    assert sorted(r["source"] for r in runs) == sorted(map(str, fake.valid))
    assert {i["path"]: i["kind"] for i in issues} == {str(p): "skipped" for p in malformed}
    for issue in issues:
        assert malformed[Path(issue["path"])] in issue["reason"], issue
    assert sorted(str(w.message).split(": ")[0] for w in caught) == sorted(map(str, malformed))
    # Every message can be written: the page (UTF-8) names each bad file and shows the good runs.
    page = R.render_html(runs, [], tmp_path / "page.html", issues=issues).read_text(encoding="utf-8")
    assert all(str(p) in page for p in malformed) and 'data-count="runs">4<' in page
    assert main([str(tmp_path / "logs"), "--out", str(tmp_path / "cli.html")]) == 0
    out, err = capsys.readouterr()
    assert "4 runs, 0 trials, 5 skipped files" in out
    warned = err.splitlines()
    assert len(warned) == len(malformed) and all(line.startswith("warning: ") for line in warned)


@pytest.mark.parametrize("case", ["missing folder", "only bad records", "empty folder"])
def test_cli_without_any_readable_record_is_one_error_line_and_exit_2(tmp_path, capsys, case):
    runs = tmp_path / "logs"
    if case == "only bad records":
        fx.write_malformed(runs)
    elif case == "empty folder":
        runs.mkdir()
    with pytest.raises(SystemExit, match="^2$") as exit_:
        main(
            [
                str(runs if case != "missing folder" else tmp_path / "nowhere"),
                "--out",
                str(tmp_path / "r.html"),
            ]
        )
    assert exit_.value.code == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if not line.startswith("warning: ")]
    assert len(errors) == 1 and errors[0].startswith("error: "), errors
    expected = {"missing folder": "nowhere does not exist", "only bad records": "5 files skipped"}
    assert expected.get(case, "nothing to report") in errors[0]
    assert not (tmp_path / "r.html").exists()


# ---------------------------------------------------------------------------------------------- plots


class _SvgPoints(HTMLParser):
    """Per figure (``data-plot``): its viewBox, and the points of each series ``<g id="NAME-s<i>">`` as (x, y)."""

    def __init__(self) -> None:
        super().__init__()
        self.points: dict[str, dict[str, list[tuple[float, float]]]] = {}
        self.boxes: dict[str, list[float]] = {}
        self._plot: str | None = None
        self._groups: list[str | None] = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "svg" and "data-plot" in a:
            self._plot = a["data-plot"]
            self.points[self._plot] = {}
            self.boxes[self._plot] = [float(v) for v in a["viewbox"].split()]
        elif tag == "g" and self._plot:
            gid = a.get("id") or ""
            series = gid if re.fullmatch(rf"{re.escape(self._plot)}-s\d+", gid) else None
            self._groups.append(series)
            if series:
                self.points[self._plot][series] = []
        elif tag == "use" and self._plot:
            series = next((g for g in reversed(self._groups) if g), None)
            if series:
                self.points[self._plot][series].append((float(a["x"]), float(a["y"])))

    def handle_endtag(self, tag):
        if tag == "svg":
            self._plot = None
        elif tag == "g" and self._groups:
            self._groups.pop()


def _points(svg: str) -> _SvgPoints:
    parsed = _SvgPoints()
    parsed.feed(svg)
    return parsed


def test_gamma_plot_draws_one_point_per_gamma_and_configuration():
    runs = [
        _run(None, sampler="dense", gamma=g, seed=s, iou_100=0.3 + g / 100)
        for g in (0.0, 1.0, 2.0)
        for s in (0, 1)
    ]
    runs += [
        _run(None, sampler="cf", gamma=2.0, iou_100=0.5),
        _run(None, sampler="cf", loss="bce", iou_100=0.1),
    ]
    table = R.gamma_table(runs)
    svg = R.gamma_plot_svg(table, "iou_100")
    assert svg.startswith('<svg class="plot" data-plot="gamma-iou_100"')  # no XML prologue inside the page
    points = _points(svg).points["gamma-iou_100"]
    # Configurations in table order (cf, dense); BCE has no γ, so it has no point.
    assert {k: len(v) for k, v in points.items()} == {"gamma-iou_100-s0": 1, "gamma-iou_100-s1": 3}
    ys = [y for _, y in sorted(points["gamma-iou_100-s1"])]
    assert ys[0] > ys[1] > ys[2]  # higher IoU is drawn higher (SVG y grows downwards)
    assert R.gamma_plot_svg(table, "iou_100") == svg  # no date or random ids: the same table, the same SVG
    with pytest.raises(ValueError, match="iou_100"):
        R.gamma_plot_svg(table, "iou_10")


def test_gamma_plot_error_bars_are_the_95_percent_interval(tmp_path):
    runs = [
        _run(None, gamma=g, seed=s, iou_100=v)
        for g, s, v in ((0.0, 0, 0.30), (0.0, 1, 0.34), (1.0, 0, 0.40), (1.0, 1, 0.41), (2.0, 0, 0.2))
    ]
    table = R.gamma_table(runs)
    svg = str(R.gamma_plot_svg(table, "iou_100"))
    group = re.search(r'<g id="gamma-iou_100-e0">(.*?)</g>', svg, re.S)
    assert group, "no error bars drawn"
    bars = [
        abs(float(a) - float(b)) for a, b in re.findall(r"M [\d.]+ ([\d.]+)\s+L [\d.]+ ([\d.]+)", group[1])
    ]
    assert len(bars) == 2  # γ = 2 has one run: no interval, no bar
    (config,) = table.configs
    ci = [table.cell(g, config, "iou_100").ci for g in (0.0, 1.0)]
    # in SVG units each bar spans the interval's 2·ci on the same y scale
    assert bars[0] / bars[1] == pytest.approx(ci[0] / ci[1], rel=1e-3)
    ys = sorted(y for _, y in _points(svg).points["gamma-iou_100"]["gamma-iou_100-s0"])
    scale = (ys[-1] - ys[0]) / (0.405 - 0.2)  # px per IoU unit, from the points at γ = 1 and γ = 2
    assert bars[0] == pytest.approx(2 * ci[0] * scale, rel=1e-3)


def test_plots_without_data_say_so():
    table = R.gamma_table([_run(None, iou_100=0.3)])  # γ not recorded
    assert "no runs with a recorded γ" in R.gamma_plot_svg(table, "iou_50")
    assert "no runs with params_m and iou_100" in R.efficiency_plot_svg([_run(None, params_m=None)])


def test_efficiency_plot_starts_at_zero_and_shows_labels_as_written():
    runs = [
        _run(None, sampler="<b>$cf$", params_m=8.4, eff_score=4.0),
        _run(None, sampler="dense", params_m=42.0, eff_score=1.0, seed=1),
        _run(None, sampler="dense", params_m=42.0, eff_score=1.1, seed=2),
    ]
    svg = R.efficiency_plot_svg(runs)
    parsed = _points(svg)
    points = parsed.points["efficiency"]
    assert sorted(len(v) for v in points.values()) == [1, 2]
    # Neither markup nor mathtext: the label is escaped text, dollars and all.
    assert "&lt;b&gt;$cf$ · r18" in svg and "<b>" not in svg
    _, _, width, height = parsed.boxes["efficiency"]
    assert all(0 <= x <= width and 0 <= y <= height for pts in points.values() for x, y in pts)


# --------------------------------------------------------------------------------------------- Optuna


def test_collect_trials_reads_complete_trials_and_counts_the_others(tmp_path):
    url = fx.write_study(tmp_path / "gamma.db", gammas=(0.5, 3.0), n_failed=2, n_pruned=1)
    issues: list[dict] = []
    trials, (summary,) = R.collect_studies(url, None, issues)
    assert [(i["kind"], i["reason"]) for i in issues] == [
        ("failed trial", "RuntimeError: CUDA out of memory (trial 0)"),
        ("failed trial", "no error recorded"),
    ]
    assert [t["gamma"] for t in trials] == [0.5, 3.0]  # from the param `model.loss.gamma`
    assert all(t["origin"] == "trial" and t["sampler"] == "coarse_fine" for t in trials)
    assert all(t["eff_score"] == pytest.approx(100 * t["iou_100"] / t["params_m"]) for t in trials)
    assert summary["states"]["COMPLETE"] == 2 and summary["states"]["FAIL"] == 2
    assert summary["states"]["PRUNED"] == 1 and summary["n_trials"] == 5
    assert R.collect_trials(tmp_path / "gamma.db", "gamma") == trials  # a plain path means SQLite


def test_journal_storage_of_multi_worker_sweeps_is_read(tmp_path):
    journal = tmp_path / "gamma.journal"
    url = fx.write_study(tmp_path / "unused.db", storage=f"journal:{journal}", gammas=(1.0, 2.0))
    assert [t["gamma"] for t in R.collect_trials(url, "gamma")] == [1.0, 2.0]
    with pytest.raises(FileNotFoundError, match="other.journal"):
        R.collect_trials(f"journal:{tmp_path / 'other.journal'}")


def test_trial_fields_come_from_params_by_their_exact_config_key(tmp_path):
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    url = f"sqlite:///{tmp_path / 'p.db'}"
    study = optuna.create_study(study_name="p", storage=url, direction="maximize")
    dist = optuna.distributions.FloatDistribution(0.0, 5.0)
    seeds = optuna.distributions.IntDistribution(0, 9)
    # Only `model.loss.gamma` is the focal-loss γ and only `seed` the run seed; other keys ending the same way
    # (a data generator's seed, another module's gamma) must not land in those fields.
    params = {"model.loss.gamma": 1.5, "model.scheduler.gamma": 0.1, "data.synthetic.seed": 5}
    dists = {"model.loss.gamma": dist, "model.scheduler.gamma": dist, "data.synthetic.seed": seeds}
    study.add_trial(
        optuna.trial.create_trial(params=params, distributions=dists, value=0.3, user_attrs={"iou_100": 0.3})
    )
    (trial,) = R.collect_trials(url, "p")
    assert trial["gamma"] == 1.5 and trial["seed"] is None
    study.add_trial(
        optuna.trial.create_trial(
            params={"model.scheduler.gamma": 0.1},
            distributions={"model.scheduler.gamma": dist},
            value=0.3,
            user_attrs={"iou_100": 0.3},
        )
    )
    assert {t["trial"]: t["gamma"] for t in R.collect_trials(url, "p")} == {0: 1.5, 1: None}


def _seeded_study(tmp_path, results_by_gamma, name="seeded"):
    """A study as the sweeper writes it with ``hydra.sweeper.seeds``: per trial the mean value and attrs, and
    each seed's result in ``seed_results``."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    url = f"sqlite:///{tmp_path / 'seeded.db'}"
    study = optuna.create_study(study_name=name, storage=url, direction="maximize", load_if_exists=True)
    dist = {"model.loss.gamma": optuna.distributions.FloatDistribution(0.0, 5.0)}
    for gamma, ious in results_by_gamma.items():
        results = [
            {
                "seed": s,
                "value": iou,
                "iou_100": iou,
                "iou_50": iou + 0.1,
                "iou_20": iou + 0.2,
                "params_m": 2.0,
            }
            for s, iou in enumerate(ious)
        ]
        attrs = {
            "seed_results": results,
            "iou_100": statistics.fmean(ious),
            "iou_100_std": statistics.stdev(ious),
            "sampler": "dense",
            "backbone": "r18",
            "loss": "focal",
            "stage": "val",
        }
        study.add_trial(
            optuna.trial.create_trial(
                params={"model.loss.gamma": gamma},
                distributions=dist,
                value=statistics.fmean(ious),
                user_attrs=attrs,
            )
        )
    return url


def test_a_seeded_trial_gives_one_record_per_seed_and_the_page_its_mean_std_and_interval(tmp_path, capsys):
    url = _seeded_study(tmp_path, {1.0: [0.30, 0.34, 0.35], 2.0: [0.40, 0.42]})
    trials, (summary,) = R.collect_studies(url, "seeded")
    assert [(t["gamma"], t["seed"], t["iou_100"]) for t in trials] == [
        (1.0, 0, 0.30), (1.0, 1, 0.34), (1.0, 2, 0.35), (2.0, 0, 0.40), (2.0, 1, 0.42)
    ]  # fmt: skip
    assert [t["value"] for t in trials[:3]] == [0.30, 0.34, 0.35]
    assert all(t["trial_value"] == pytest.approx(0.33) for t in trials[:3])
    assert trials[0]["source"] == "optuna:seeded/trial 0 seed 0"
    assert "seed_results" not in trials[0] and "iou_100_std" not in trials[0]
    assert summary["reported"] == 2  # trials, not seeds
    table = R.gamma_table(trials)
    cell = table.cell(1.0, table.configs[0], "iou_100")
    assert (cell.n, cell.mean) == (3, pytest.approx(0.33)) and table.seeds[(1.0, table.configs[0])] == [
        0,
        1,
        2,
    ]
    page = R.render_html([], trials, tmp_path / "r.html", studies=[summary]).read_text()
    assert 'data-count="trials">2<' in page
    for ious in ([0.30, 0.34, 0.35], [0.40, 0.42]):
        mean, std = statistics.fmean(ious), statistics.stdev(ious)
        assert f"{100 * mean:.2f} ± {100 * std:.2f} (n={len(ious)})<br>" in page
        assert f"95 % CI {_interval(ious)}</span>" in page
    assert main(["--storage", url, "--out", str(tmp_path / "cli.html")]) == 0
    assert "0 runs, 2 trials" in capsys.readouterr().out


def test_a_trial_with_malformed_seed_results_is_skipped_and_named(tmp_path):
    import optuna

    url = _seeded_study(tmp_path, {1.0: [0.3, 0.4]})
    study = optuna.load_study(study_name="seeded", storage=url)
    study.add_trial(
        optuna.trial.create_trial(value=0.3, user_attrs={"seed_results": "0.3,0.4", "iou_100": 0.3})
    )
    issues: list[dict] = []
    with pytest.warns(R.ReportWarning, match="seed_results"):
        trials, _ = R.collect_studies(url, "seeded", issues)
    assert len(trials) == 2 and [i["path"] for i in issues] == ["optuna:seeded/trial 1"]


def test_run_records_of_every_schema_version_are_read_and_newer_ones_skipped(tmp_path):
    from bev360.record import SCHEMA_VERSION, RunRecord, write_record

    _write(tmp_path / "v0" / "metrics.json", _run(tmp_path, gamma=1.0))  # before the version key
    write_record(tmp_path / "v1" / "metrics.json", RunRecord.from_dict(_run(tmp_path, gamma=2.0)))
    newer = _write(tmp_path / "v9" / "metrics.json", {"schema_version": SCHEMA_VERSION + 1, **_run(tmp_path)})
    issues: list[dict] = []
    with pytest.warns(R.ReportWarning, match="upgrade bev360"):
        runs = R.collect_runs(tmp_path, issues)
    assert sorted((r["gamma"], r["schema_version"]) for r in runs) == [(1.0, 0), (2.0, SCHEMA_VERSION)]
    assert [(i["path"], i["kind"]) for i in issues] == [(str(newer), "skipped")]
    assert "schema version" in issues[0]["reason"] and not issues[0]["reason"].startswith(str(newer))


def test_trial_and_its_run_folder_count_once(tmp_path):
    run_dir = tmp_path / "logs" / "trial_0"
    _write(run_dir / "metrics.json", _run(tmp_path, sampler="dense", backbone="resnet101", steps=123))
    # write_study points trial i at <db folder>/trial_<i>, so the study goes next to the run folder.
    url = fx.write_study(
        tmp_path / "logs" / "s.db", name="g2", gammas=(0.5,), n_failed=0, n_pruned=0, filled=False
    )
    (trial,) = R.collect_trials(url, "g2")
    assert trial["run_dir"] == str(run_dir)
    # The run's own metrics fill the gaps; the trial's user attrs win where both have a value.
    assert trial["steps"] == 123 and trial["gamma"] == 0.5
    assert trial["backbone"] == "efficientnet_b4" and trial["iou_50"] != 0.4
    runs = R.collect_runs(tmp_path / "logs")
    assert len(R.unique_records(runs, [trial])) == 1


def test_storage_password_comes_from_the_environment_through_oc_env(tmp_path, monkeypatch, capsys):
    url = fx.write_study(tmp_path / "s.db", name="g", gammas=(1.0,))
    templated = url.replace(str(tmp_path), "${oc.env:H5_STUDY_DIR}")
    monkeypatch.setenv("H5_STUDY_DIR", str(tmp_path))
    assert main(["--storage", templated, "--study", "g", "--out", str(tmp_path / "r.html")]) == 0
    assert "1 trials" in capsys.readouterr().out
    monkeypatch.delenv("H5_STUDY_DIR")
    with pytest.raises(SystemExit, match="^2$") as exit_:
        main(["--storage", templated, "--study", "g", "--out", str(tmp_path / "r.html")])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "--storage" in err and "H5_STUDY_DIR" in err


def test_storage_errors_are_clear_and_create_nothing(tmp_path):
    missing = tmp_path / "nope.db"
    with pytest.raises(FileNotFoundError, match="nope.db"):
        R.collect_trials(f"sqlite:///{missing}")
    with pytest.raises(FileNotFoundError, match="nope.db"):
        R.collect_trials(missing)
    assert not missing.exists()
    url = fx.write_study(tmp_path / "s.db", name="alpha", gammas=(1.0,))
    with pytest.raises(KeyError, match="alpha"):
        R.collect_trials(url, "beta")
    assert R.redact("postgresql://bev:secret@db:5432/optuna") == "postgresql://bev:***@db:5432/optuna"
    assert R.redact(url) == url


# ----------------------------------------------------------------------------------------------- page


def _data_uris(page: str) -> list[bytes]:
    return [base64.b64decode(m) for m in re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)]


def test_render_html_is_self_contained(tmp_path):
    fake = fx.write_runs(tmp_path / "logs", pictures=3)
    url = fx.write_study(tmp_path / "s.db")
    issues: list[dict] = []
    with pytest.warns(R.ReportWarning):
        runs = R.collect_runs(tmp_path / "logs", issues)
    trials, studies = R.collect_studies(url, None, issues)
    page = R.render_html(
        runs, trials, tmp_path / "r" / "index.html", studies=studies, issues=issues
    ).read_text()
    # Offline: nothing fetched (the SVG namespaces are identifiers, #… references point inside the page).
    assert not re.search(r'(src|href)="(?!data:|#)', page)
    assert "<link" not in page and "<script src" not in page
    pictures = _data_uris(page)
    assert len(pictures) == 3
    for png in pictures:
        img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (R.PICTURE_MAX_SIDE, R.PICTURE_MAX_SIDE, 3)  # 400 px written, downscaled
    for g in sorted({m["gamma"] for m in fake.metrics} | {t["gamma"] for t in trials}):
        assert f'<tr data-gamma="{g:g}">' in page
    for bad in fake.bad:
        assert str(bad) in page
    assert 'data-count="skipped">3<' in page and 'data-count="trials">4<' in page
    assert page.count('<svg class="plot"') == 4
    # Four inline SVGs share one document: every id they refer to is defined exactly once.
    refs = set(re.findall(r'href="#([^"]+)"', page)) | set(re.findall(r"url\(#([^)]+)\)", page))
    assert refs and all(page.count(f' id="{ref}"') == 1 for ref in refs)


def test_page_shows_mean_std_interval_and_val_beside_test(tmp_path):
    runs = [
        _run(None, gamma=1.0, seed=s, iou_100=v, stage="val", val={"iou_100": v}, test={"iou_100": t})
        for s, v, t in ((0, 0.30, 0.26), (1, 0.34, 0.27), (2, 0.35, 0.31))
    ]
    page = R.render_html(runs, [], tmp_path / "page.html").read_text()
    gamma = re.search(r'<table class="gamma">.*?</table>', page, re.S)[0]
    mean, std = statistics.fmean([0.30, 0.34, 0.35]), statistics.stdev([0.30, 0.34, 0.35])
    assert f'data-n="3">{100 * mean:.2f} ± {100 * std:.2f} (n=3)<br>' in gamma
    assert f"95 % CI {_interval([0.30, 0.34, 0.35])}" in gamma
    stages = re.search(r'<table class="stages">.*?</table>', page, re.S)[0]
    (row,) = re.findall(r'<tr data-point="dense · r18 γ=1">(.*?)</tr>', stages, re.S)
    assert "0, 1, 2 (n=3)" in row
    cells = re.findall(r"<td[^>]*>(.*?)</td>", row, re.S)[2:]  # after the configuration and the seeds
    assert len(cells) == 6  # val IoU_100/50/20, then test IoU_100/50/20
    assert cells[0].startswith(f"{100 * mean:.2f} ± {100 * std:.2f} (n=3)") and cells[1] == "–"
    test_ious = [0.26, 0.27, 0.31]
    assert cells[3].startswith(
        f"{100 * statistics.fmean(test_ious):.2f} ± {100 * statistics.stdev(test_ious):.2f}"
    )
    assert _interval(test_ious) in cells[3]


@pytest.mark.slow
def test_a_two_seed_grid_reports_the_mean_and_std_of_its_records(tmp_path, tiny_dataset):
    """The γ grid (sweeps/gamma_grid.yaml) with `seed=0,1`, two γ values, debug=smoke on the tiny set: each run
    records its seed, and the report aggregates the runs that differ only in seed."""
    from bev360.record import read_record
    from helpers.config import TINY_GRID

    cmd = [
        sys.executable,
        "-m",
        "bev360.train",
        "--config-dir",
        str(REPO / "sweeps"),
        "--config-name",
        "gamma_grid",
    ]
    cmd += ["debug=smoke", f"data.root={tiny_dataset}", "data.synthetic=null", "data.image_size=[64,128]"]
    cmd += ["data.val_source=test_block", *TINY_GRID, f"paths.log_dir={tmp_path}", "~logger"]
    cmd += ["model.loss.gamma=0,2", "seed=0,1"]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    files = sorted((tmp_path / "gamma_grid" / "multiruns").glob("*/*/metrics.json"))
    records = [read_record(f, legacy=False) for f in files]
    assert sorted((r.gamma, r.seed) for r in records) == [(0.0, 0), (0.0, 1), (2.0, 0), (2.0, 1)]
    runs = R.collect_runs(tmp_path)
    table = R.gamma_table(runs)
    (config,) = table.configs  # the seeds are one configuration, not two
    assert table.gammas == [0.0, 2.0]
    page = R.render_html(runs, [], tmp_path / "index.html").read_text()
    for gamma in (0.0, 2.0):
        mine = [r for r in records if r.gamma == gamma]
        assert sorted(table.seeds[(gamma, config)]) == [0, 1]
        for key in R.IOU_KEYS:
            values = [getattr(r, key) for r in mine]
            cell = table.cell(gamma, config, key)
            assert cell.n == 2
            assert cell.mean == pytest.approx(statistics.fmean(values))
            assert cell.std == pytest.approx(statistics.stdev(values))
            assert cell.ci == pytest.approx(T_975[2] * statistics.stdev(values) / 2**0.5, rel=1e-4)
            for stage in ("val", "test"):
                section = [getattr(r, stage)[key] for r in mine]
                assert table.stage_cell(gamma, config, stage, key).mean == pytest.approx(
                    statistics.fmean(section)
                )
        ious = [r.iou_100 for r in mine]
        assert f"{100 * statistics.fmean(ious):.2f} ± {100 * statistics.stdev(ious):.2f} (n=2)" in page


def test_values_from_records_are_escaped_in_the_page(tmp_path):
    evil = "<script>alert(1)</script>"
    _write(tmp_path / "<script>x" / "metrics.json", _run(tmp_path, sampler=evil, experiment=evil, gamma=1.0))
    (run,) = R.collect_runs(tmp_path)
    page = R.render_html([run], [], tmp_path / "page.html", title="a <i>title</i>").read_text()
    assert page.count("<script") == 1  # the page's own sort script, nothing from the record
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in page and "&lt;script&gt;x" in page
    assert "<title>a &lt;i&gt;title&lt;/i&gt;</title>" in page


def test_templates_ship_in_the_wheel():
    tomllib = require_module("tomllib" if sys.version_info >= (3, 11) else "tomli", "pip install tomli")
    patterns = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    templates = [p.name for p in (resources.files("bev360.report") / "templates").iterdir()]
    assert "page.html.j2" in templates
    for name in templates:
        assert any(fnmatch.fnmatch(f"templates/{name}", pat) for pat in patterns["bev360.report"]), name


def test_render_html_without_runs_and_with_a_broken_picture(tmp_path):
    empty = R.render_html([], [], tmp_path / "empty.html").read_text()
    assert "No runs found" in empty and 'data-count="runs">0<' in empty
    broken = _write(tmp_path / "run" / "bev.png", "not a png")
    _write(tmp_path / "run" / "metrics.json", _run(tmp_path, bev_picture="bev.png"))
    _write(tmp_path / "run2" / "metrics.json", _run(tmp_path, bev_picture="gone.png"))
    runs = R.collect_runs(tmp_path)
    with pytest.warns(R.ReportWarning, match="bev.png"):
        page = R.render_html(runs, [], tmp_path / "page.html").read_text()
    assert _data_uris(page) == []
    assert str(broken.resolve()) in page and "gone.png not found" in page


def test_cli_writes_the_report(tmp_path, monkeypatch, capsys):
    fx.write_runs(tmp_path / "logs", bad=False, pictures=1)
    (tmp_path / "logs" / "optuna").mkdir()
    fx.write_study(tmp_path / "logs" / "optuna" / "gamma.db", name="gamma")
    monkeypatch.chdir(tmp_path)
    # Default runs folder and default storage logs/optuna/<study>.db.
    assert main(["--study", "gamma", "--out", "reports/index.html"]) == 0
    assert "20 runs, 4 trials, 0 skipped" in capsys.readouterr().out
    page = (tmp_path / "reports" / "index.html").read_text()
    assert "optuna:gamma/trial 0" in page
    with pytest.raises(SystemExit, match="^2$") as exit_info:
        main(["--study", "a", "--study", "b", "--storage", "x.db", "--storage", "y.db", "--storage", "z.db"])
    assert exit_info.value.code == 2
    with pytest.raises(SystemExit, match="^2$"):
        main(["--study", "missing"])
    assert "logs/optuna/missing.db" in capsys.readouterr().err


def test_module_runs_as_a_script(tmp_path):
    fx.write_runs(tmp_path / "logs", gammas=(1.0,), seeds=(0,), bad=False, pictures=0)
    out = tmp_path / "index.html"
    proc = subprocess.run(
        [sys.executable, "-m", "bev360.report", str(tmp_path / "logs"), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    assert out.is_file() and "2 runs" in proc.stdout


# -------------------------------------------------------------------------------------- real browser

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
# A hook injected ahead of the page's own script: uncaught errors and console.error land on <html>, where
# --dump-dom can read them (no DevTools client needed).
ERROR_HOOK = """<script>(function () {
  var errors = [];
  function keep(msg) { errors.push(String(msg));
    document.documentElement.setAttribute('data-js-errors', JSON.stringify(errors)); }
  window.addEventListener('error', function (e) { keep(e.message || 'resource failed to load'); }, true);
  window.addEventListener('unhandledrejection', function (e) { keep(e.reason); });
  var original = console.error;
  console.error = function () { keep(Array.prototype.join.call(arguments, ' ')); original.apply(console, arguments); };
})();</script>"""


def _chromium() -> str:
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    missing_program(  # skips, or fails under CI=true
        "no Chromium on PATH (tried chromium, chromium-browser, google-chrome): apt-get install -y chromium"
    )
    raise AssertionError("unreachable: missing_program skips or fails")


def _browse(page: Path, tmp: Path, *extra: str) -> subprocess.CompletedProcess:
    """Open ``page`` in headless Chromium with the given mode flags (--dump-dom, --screenshot=...)."""
    hooked = tmp / f"hooked_{page.name}"
    hooked.write_text(page.read_text().replace("<head>", "<head>" + ERROR_HOOK, 1))
    profile = tmp / f"profile{len(list(tmp.glob('profile*')))}"
    cmd = [
        _chromium(),
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--enable-logging=stderr",
        "--v=0",
        f"--user-data-dir={profile}",
        "--window-size=1400,2000",
        *extra,
        hooked.as_uri(),
    ]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


class _DomSummary(HTMLParser):
    """What the browser test checks in the rendered DOM."""

    def __init__(self) -> None:
        super().__init__()
        self.attrs: dict[str, dict] = {}
        self.gamma_rows: list[str] = []
        self.images: list[str] = []
        self.svg = ""  # the figures' markup as the browser holds it, for _SvgPoints
        self._in_svg = 0

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag in ("html", "body"):
            self.attrs[tag] = a
        elif tag == "tr" and "data-gamma" in a:
            self.gamma_rows.append(a["data-gamma"])
        elif tag == "img":
            self.images.append(a.get("src", ""))
        self._in_svg += tag == "svg"
        if self._in_svg:
            self.svg += self.get_starttag_text() or ""

    def handle_endtag(self, tag):
        if self._in_svg:
            self.svg += f"</{tag}>"
        self._in_svg -= tag == "svg"


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("report")
    fake = fx.write_runs(tmp / "logs", pictures=3)
    url = fx.write_study(tmp / "s.db", gammas=(0.25, 3.0))
    issues: list[dict] = []
    with pytest.warns(R.ReportWarning):
        runs = R.collect_runs(tmp / "logs", issues)
    trials, studies = R.collect_studies(url, None, issues)
    page = R.render_html(runs, trials, tmp / "index.html", studies=studies, issues=issues)
    return tmp, page, fake, trials


def test_browser_harness_catches_script_errors(tmp_path):
    page = _write(
        tmp_path / "bad.html", "<html><head></head><body><script>console.error('boom');nope();</script>"
    )
    proc = _browse(page, tmp_path, "--dump-dom")
    dom = _DomSummary()
    dom.feed(proc.stdout)
    errors = json.loads(dom.attrs["html"]["data-js-errors"])
    assert "boom" in errors and any("nope" in e for e in errors)


def test_report_renders_in_chromium(rendered):
    tmp, page, fake, trials = rendered
    proc = _browse(page, tmp, "--dump-dom")
    assert proc.returncode == 0, proc.stderr[-2000:]
    dom = _DomSummary()
    dom.feed(proc.stdout)
    assert "data-js-errors" not in dom.attrs["html"], dom.attrs["html"].get("data-js-errors")
    assert "Uncaught" not in proc.stderr
    assert dom.attrs["body"].get("data-ready") == "1"  # the page's own script ran to the end
    gammas = sorted({m["gamma"] for m in fake.metrics} | {t["gamma"] for t in trials})
    assert dom.gamma_rows == [f"{g:g}" for g in gammas]
    # One point per (configuration, γ) with runs; the trials' γ values only exist for coarse_fine.
    n_points = 2 * len(fx.GAMMAS) + len({t["gamma"] for t in trials} - set(fx.GAMMAS))
    plots = _points(dom.svg)
    assert sorted(plots.points) == sorted([f"gamma-{k}" for k in R.IOU_KEYS] + ["efficiency"])
    for name, series in plots.points.items():
        _, _, width, height = plots.boxes[name]
        assert all(0 <= x <= width and 0 <= y <= height for pts in series.values() for x, y in pts), name
    for key in R.IOU_KEYS:
        assert sum(map(len, plots.points[f"gamma-{key}"].values())) == n_points
    assert sum(map(len, plots.points["efficiency"].values())) == len(fake.metrics) + len(trials)
    assert len([src for src in dom.images if src.startswith("data:image/png;base64,")]) == 3


@pytest.mark.parametrize("ci", ["true", ""], ids=["ci-fails", "local-skips"])
def test_missing_chromium_fails_under_ci_and_skips_otherwise(tmp_path, ci):
    (tmp_path / "bin").mkdir()  # a PATH with no browser on it
    node = f"{Path(__file__).relative_to(REPO)}::test_report_renders_in_chromium"
    proc = run_test_node(node, {"PATH": str(tmp_path / "bin"), "CI": ci})
    if ci:
        assert proc.returncode == 1 and "1 failed" in proc.stdout, proc.stdout[-2000:]
        assert "no Chromium on PATH" in proc.stdout and "CI=true" in proc.stdout
    else:
        assert proc.returncode == 0 and "1 skipped" in proc.stdout, proc.stdout[-2000:]


def test_report_screenshot_is_readable(rendered):
    tmp, page, _, _ = rendered
    shot = tmp / "report.png"
    proc = _browse(page, tmp, f"--screenshot={shot}")
    assert proc.returncode == 0 and shot.is_file(), proc.stderr[-2000:]
    img = cv2.imread(str(shot), cv2.IMREAD_COLOR)
    assert img.shape == (2000, 1400, 3)
    # The plots were painted: the first series colour (#0072B2, BGR 178,114,0) covers a visible area.
    blue = np.all(np.abs(img.astype(int) - (178, 114, 0)) <= 12, axis=-1)
    assert blue.sum() > 200
    assert img.std() > 20  # not a blank or error page

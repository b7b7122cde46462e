"""IoU-per-range report: finished runs (``metrics.json``) and Optuna trials → one self-contained HTML page.

The page holds the focal-loss γ sweep per sampler × backbone (the paper's Table II: IoU_100/50/20 against γ, as
line plots and a table, mean ± std over seeds), the efficiency score against parameters (Table III), the best
runs by IoU_100, sample BEV pictures and the files that were skipped. It works offline: inline CSS, inline SVG
drawn here, a few lines of inline script, pictures as base64 PNG data URIs.

Facts: model_and_training.md §6.3 (efficiency score), platform_notes.md §2.6 (inside a γ sweep the efficiency
score ranks trials exactly like IoU_100, so it is shown across configurations only) and §4.2 (dashboard names).

    python -m bev360.report logs/ --study gamma --out reports/index.html
"""

from __future__ import annotations

import argparse
import base64
import html
import math
import statistics
import sys
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit, urlunsplit

from bev360.record import IOU_FIELDS, METRICS_FILE, PARAM_FIELDS, RecordError, RunRecord, read_record

# The efficiency score of the run record, under the name the report has always offered.
from bev360.record import eff_score as efficiency

#: IoU keys of metrics.json, by square side length in metres (data_and_eval.md §5).
IOU_KEYS = IOU_FIELDS
RANGE_LABELS = {"iou_100": "IoU_100", "iou_50": "IoU_50", "iou_20": "IoU_20"}
#: Fields that tell configurations apart in the tables; the last three only label a column when they vary.
CONFIG_FIELDS = ("sampler", "backbone", "experiment", "stage", "compat")
DEFAULT_RUNS_DIR = "logs"
DEFAULT_OPTUNA_DIR = Path("logs") / "optuna"
PICTURE_MAX_SIDE = 256

#: Okabe-Ito: distinguishable for colour-blind readers and in greyscale print.
_PALETTE = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#7F7F00", "#000000")


class ReportWarning(UserWarning):
    """A metrics file, trial or picture the report skipped or corrected."""


# --------------------------------------------------------------------------------------------- records


def _note(issues: list[dict] | None, path: str, reason: str, kind: str = "skipped") -> None:
    warnings.warn(f"{path}: {reason}", ReportWarning, stacklevel=3)
    if issues is not None:
        issues.append({"path": path, "reason": reason, "kind": kind})


def _finished(record: RunRecord, source: str) -> dict[str, Any]:
    """A checked run record as a plain dict, if it has an IoU; else RecordError (not a finished run)."""
    if all(getattr(record, key) is None for key in IOU_KEYS):
        raise RecordError(
            "none of iou_100 / iou_50 / iou_20 is set; this is not a finished run's metrics", source
        )
    return record.to_dict()


def _check_eff_score(record: dict[str, Any], where: str, issues: list[dict] | None) -> None:
    """Fill in a missing eff_score; replace (and report) one that disagrees with its definition."""
    iou, params = record.get("iou_100"), record.get("params_m")
    if iou is None or params is None:
        return
    expected = efficiency(iou, params)
    recorded = record.get("eff_score")
    if recorded is not None and not math.isclose(recorded, expected, rel_tol=1e-3, abs_tol=1e-6):
        _note(
            issues,
            where,
            f"eff_score {recorded:.4g} ≠ 100·iou_100/params_m = {expected:.4g}; the report uses the latter",
            kind="corrected",
        )
    record["eff_score"] = expected


def _resolve_picture(record: dict[str, Any], base: Path | None) -> None:
    """Make ``bev_picture`` an absolute path when the file exists (relative to the run folder first)."""
    pic = record.get("bev_picture")
    if not pic:
        record["bev_picture"] = None
        return
    candidates = [Path(pic)]
    if not Path(pic).is_absolute():
        candidates = [
            d / pic for d in (base, Path(record["run_dir"]) if record.get("run_dir") else None) if d
        ]
        candidates.append(Path(pic))
    found = next((c for c in candidates if c.is_file()), None)
    record["bev_picture"] = str(found.resolve()) if found else None
    record["bev_picture_missing"] = None if found else str(pic)


def read_metrics(path: str | Path, issues: list[dict] | None = None) -> dict[str, Any] | None:
    """One run's metrics.json as a validated record, or None (with a ReportWarning and an entry in ``issues``)."""
    path = Path(path)
    try:
        record = _finished(read_record(path), str(path))
    except RecordError as err:
        _note(issues, str(path), err.reason)
        return None
    record.update(origin="run", source=str(path))
    if not record.get("run_dir"):
        record["run_dir"] = str(path.parent)
    _check_eff_score(record, str(path), issues)
    _resolve_picture(record, path.parent)
    return record


def collect_runs(paths: str | Path | Iterable[str | Path], issues: list[dict] | None = None) -> list[dict]:
    """Every valid metrics.json under ``paths`` (folders searched recursively, or files), as records.

    Bad files are skipped with a ReportWarning and, when ``issues`` is given, an entry ``{path, reason, kind}``.
    """
    if isinstance(paths, (str, Path)):
        paths = [paths]
    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            files.extend(sorted(p.rglob(METRICS_FILE)))
        elif p.is_file():
            files.append(p)
        else:
            raise FileNotFoundError(
                f"runs path {p} does not exist; pass the folder that holds the runs (default `logs/`, where "
                "`python -m bev360.train` writes) or a metrics.json file"
            )
    seen: set[Path] = set()
    records = []
    for f in files:
        if f.resolve() in seen:
            continue
        seen.add(f.resolve())
        record = read_metrics(f, issues)
        if record is not None:
            records.append(record)
    return sorted(records, key=_sort_key)


def _sort_key(r: Mapping[str, Any]) -> tuple:
    return (
        str(r.get("sampler") or ""),
        str(r.get("backbone") or ""),
        -1.0 if r.get("gamma") is None else r["gamma"],
        -1 if r.get("seed") is None else r["seed"],
        str(r.get("source")),
    )


# ---------------------------------------------------------------------------------------------- Optuna


def storage_url(storage: str | Path) -> str:
    """An Optuna storage as a URL (SQLAlchemy or ``journal:<file>``); a plain path means SQLite. Missing files raise."""
    text = str(storage)
    if text.startswith("journal:"):
        path = Path(text.removeprefix("journal:").removeprefix("//"))
        if not path.is_file():
            raise FileNotFoundError(f"Optuna storage {text}: no journal file at {path}; check --storage")
        return text
    if "://" not in text:
        path = Path(text)
        if not path.is_file():
            raise FileNotFoundError(
                f"Optuna storage {path} does not exist; run `python -m bev360.sweep` first"
            )
        return f"sqlite:///{path.resolve()}"
    if text.startswith("sqlite:///") and text != "sqlite:///:memory:":
        # Optuna would silently create an empty database at a mistyped path.
        path = Path(text[len("sqlite:///") :])
        if not path.is_file():
            raise FileNotFoundError(
                f"Optuna storage {text}: no database file at {path}; check --storage or run the sweep first"
            )
    return text


def redact(url: str) -> str:
    """A storage URL fit to print: any password replaced by ***."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    netloc = parts.netloc.replace(f":{parts.password}@", ":***@", 1)
    return urlunsplit(parts._replace(netloc=netloc))


def _trial_record(trial: Any, study: str, url: str, issues: list[dict] | None) -> dict[str, Any] | None:
    where = f"optuna:{study}/trial {trial.number}"
    raw: dict[str, Any] = {}
    run_dir = trial.user_attrs.get("run_dir")
    if isinstance(run_dir, str) and (Path(run_dir) / METRICS_FILE).is_file():
        # The run's own record fills in what the trial did not store (sampler, backbone, picture, …). A bad one
        # is passed over: the trial's attributes stand alone, and collect_runs lists the file when it scans it.
        try:
            raw.update(read_record(Path(run_dir) / METRICS_FILE).to_dict())
        except RecordError:
            pass
    for name, value in trial.params.items():
        # Only parameters whose config key sets a record field ("model.loss.gamma" → gamma), by exact name.
        if name in PARAM_FIELDS:
            raw[PARAM_FIELDS[name]] = value
    raw.update(trial.user_attrs)
    try:
        record = _finished(RunRecord.from_dict(raw, source=where), where)
    except RecordError as err:
        _note(issues, where, err.reason)
        return None
    record.update(
        origin="trial", source=where, study=study, storage=redact(url), trial=trial.number, value=trial.value
    )
    _check_eff_score(record, where, issues)
    _resolve_picture(record, Path(run_dir) if isinstance(run_dir, str) else None)
    return record


def collect_studies(
    storage: str | Path, study_name: str | None = None, issues: list[dict] | None = None
) -> tuple[list[dict], list[dict]]:
    """COMPLETE trials of one study (or every study in ``storage``) as records, and one summary per study."""
    import optuna

    url = storage_url(storage)
    opened: Any = url
    if url.startswith("journal:"):
        # The sweep's multi-worker format (bev360.sweep.open_storage writes it); read with the default lock.
        from optuna.storages.journal import JournalFileBackend

        opened = optuna.storages.JournalStorage(
            JournalFileBackend(url.removeprefix("journal:").removeprefix("//"))
        )
    names = [s.study_name for s in optuna.get_all_study_summaries(opened, include_best_trial=False)]
    if study_name is not None:
        if study_name not in names:
            raise KeyError(
                f"no study {study_name!r} in {redact(url)}; studies there: {', '.join(names) or 'none'}"
            )
        names = [study_name]
    trials: list[dict] = []
    summaries: list[dict] = []
    for name in names:
        study = optuna.load_study(study_name=name, storage=opened)
        frozen = study.get_trials(deepcopy=False)
        states = {s.name: 0 for s in optuna.trial.TrialState}
        for t in frozen:
            states[t.state.name] += 1
            if t.state == optuna.trial.TrialState.FAIL and issues is not None:
                # Counted, not warned about: the sweep already logged it; the page lists why it failed.
                reason = str(t.user_attrs.get("error") or "no error recorded")
                issues.append(
                    {"path": f"optuna:{name}/trial {t.number}", "reason": reason, "kind": "failed trial"}
                )
        kept = [
            r
            for t in frozen
            if t.state == optuna.trial.TrialState.COMPLETE
            and (r := _trial_record(t, name, url, issues)) is not None
        ]
        trials.extend(kept)
        summaries.append(
            {
                "study": name,
                "storage": redact(url),
                "directions": [d.name.lower() for d in study.directions],
                "n_trials": len(frozen),
                "states": states,
                "reported": len(kept),
            }
        )
    return sorted(trials, key=_sort_key), summaries


def collect_trials(
    storage: str | Path, study_name: str | None = None, issues: list[dict] | None = None
) -> list[dict]:
    """COMPLETE trials of one study (or every study in ``storage``), with their user attrs, as records."""
    return collect_studies(storage, study_name, issues)[0]


def unique_records(runs: Sequence[dict], trials: Sequence[dict]) -> list[dict]:
    """Runs plus the trials whose run folder is not among the runs (a trial and its metrics.json count once)."""
    dirs = {Path(r["run_dir"]).resolve() for r in runs if r.get("run_dir")}
    extra = [t for t in trials if not t.get("run_dir") or Path(t["run_dir"]).resolve() not in dirs]
    return list(runs) + extra


# ----------------------------------------------------------------------------------------------- tables


@dataclass(frozen=True)
class Cell:
    """Mean and sample standard deviation (None for a single run) of one metric over repeated runs."""

    mean: float
    std: float | None
    n: int

    @classmethod
    def of(cls, values: Sequence[float]) -> Cell:
        """Aggregate the given values."""
        return cls(
            statistics.fmean(values), statistics.stdev(values) if len(values) > 1 else None, len(values)
        )

    def percent(self) -> str:
        """``41.23 ± 0.52`` in percent (IoU) with the count when more than one run."""
        text = f"{100 * self.mean:.2f}"
        if self.std is not None:
            text += f" ± {100 * self.std:.2f}"
        return text + (f" (n={self.n})" if self.n > 1 else "")


def _row_key(r: Mapping[str, Any]) -> float | str:
    if r.get("loss") == "bce":
        return "bce"  # BCE has no γ; its runs get a row of their own
    return "?" if r.get("gamma") is None else round(float(r["gamma"]), 6)


def _row_order(key: float | str) -> tuple:
    return (0, key, "") if isinstance(key, float) else (1, 0.0, key)


def row_label(key: float | str) -> str:
    """How a Table II row is named: the γ value, ``bce`` or ``?`` (γ not recorded)."""
    return f"{key:g}" if isinstance(key, float) else key


def _shown_fields(records: Sequence[Mapping[str, Any]]) -> tuple[str, ...]:
    """Sampler, backbone, and each further config field that takes two values within one sampler × backbone."""
    groups: dict[tuple, list[Mapping[str, Any]]] = {}
    for r in records:
        groups.setdefault((r.get("sampler"), r.get("backbone")), []).append(r)
    # A field that is null on some runs (e.g. trials without `stage`) only splits them where it has two values.
    extra = tuple(
        f
        for f in CONFIG_FIELDS[2:]
        if any(len({m.get(f) for m in members if m.get(f) is not None}) > 1 for members in groups.values())
    )
    return CONFIG_FIELDS[:2] + extra


def _config_key(r: Mapping[str, Any], shown: Sequence[str]) -> tuple:
    return tuple(str(r.get(f) or "?") for f in shown)


def _configs_of(records: Sequence[Mapping[str, Any]]) -> tuple[list[tuple], tuple[str, ...]]:
    """Distinct configurations (tuples over the shown fields) and the fields shown."""
    shown = _shown_fields(records)
    return sorted({_config_key(r, shown) for r in records}), shown


@dataclass
class GammaTable:
    """The paper's Table II: one row per γ, one column per configuration × range, mean ± std over seeds."""

    configs: list[tuple]
    config_labels: dict[tuple, str]
    gammas: list[float | str]
    fields: tuple[str, ...] = CONFIG_FIELDS[:2]  # what each configuration tuple holds
    cells: dict[tuple, Cell] = field(default_factory=dict)  # (γ row, config, iou key) → Cell
    seeds: dict[tuple, list] = field(default_factory=dict)  # (γ row, config) → seeds of the runs

    def cell(self, gamma: float | str, config: tuple, key: str) -> Cell | None:
        """The aggregate for one γ row, configuration and range, or None when no run has it."""
        return self.cells.get((gamma, config, key))

    def columns(self) -> list[str]:
        """Flat column names ``<sampler · backbone> <IoU_range>`` after ``γ``."""
        return ["γ"] + [f"{self.config_labels[c]} {RANGE_LABELS[k]}" for c in self.configs for k in IOU_KEYS]

    def rows(self) -> list[dict[str, Any]]:
        """One dict per γ row: ``γ`` and, per column, ``{"mean", "std", "n"}`` or None."""
        out = []
        for g in self.gammas:
            row: dict[str, Any] = {"γ": row_label(g)}
            for c in self.configs:
                for k in IOU_KEYS:
                    cell = self.cell(g, c, k)
                    row[f"{self.config_labels[c]} {RANGE_LABELS[k]}"] = (
                        None if cell is None else {"mean": cell.mean, "std": cell.std, "n": cell.n}
                    )
            out.append(row)
        return out

    def to_text(self) -> str:
        """The table as aligned plain text, IoU in percent."""
        header = self.columns()
        body = [
            [row_label(g)]
            + [
                (cell.percent() if (cell := self.cell(g, c, k)) else "–")
                for c in self.configs
                for k in IOU_KEYS
            ]
            for g in self.gammas
        ]
        widths = [max(len(line[i]) for line in [header, *body]) for i in range(len(header))]
        lines = ["  ".join(text.rjust(w) for text, w in zip(line, widths)) for line in [header, *body]]
        return "IoU (%) per range against focal-loss γ\n" + "\n".join(lines)

    def __repr__(self) -> str:
        return self.to_text()

    def to_html(self) -> str:
        """The table as an HTML <table> (two header rows: configuration, range)."""
        return _gamma_table_html(self)

    def _repr_html_(self) -> str:
        return self.to_html()


def gamma_table(runs: Sequence[Mapping[str, Any]]) -> GammaTable:
    """Aggregate runs into Table II: rows γ (then ``bce``, ``?``), columns configuration × IoU range."""
    configs, shown = _configs_of(runs)
    labels = {c: " · ".join(c) for c in configs}
    groups: dict[tuple, list[Mapping[str, Any]]] = {}
    for r in runs:
        groups.setdefault((_row_key(r), _config_key(r, shown)), []).append(r)
    table = GammaTable(
        configs=configs,
        config_labels=labels,
        gammas=sorted({g for g, _ in groups}, key=_row_order),
        fields=shown,
    )
    for (g, c), members in groups.items():
        table.seeds[(g, c)] = [m.get("seed") for m in members]
        for k in IOU_KEYS:
            values = [m[k] for m in members if m.get(k) is not None]
            if values:
                table.cells[(g, c, k)] = Cell.of(values)
    return table


def efficiency_table(runs: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The paper's Table III: per configuration its parameters, best γ row by mean IoU_100, and efficiency score."""
    table = gamma_table(runs)
    out = []
    for c in table.configs:
        members = [r for r in runs if _config_key(r, table.fields) == c]
        params = [r["params_m"] for r in members if r.get("params_m") is not None]
        candidates = [(cell.mean, g, cell) for g in table.gammas if (cell := table.cell(g, c, "iou_100"))]
        if not candidates:
            continue
        _, best_g, best = max(candidates, key=lambda t: t[0])
        params_m = statistics.fmean(params) if params else None
        out.append(
            {
                "config": table.config_labels[c],
                "params_m": params_m,
                "best_gamma": row_label(best_g),
                "iou_100": best,
                "eff_score": efficiency(best.mean, params_m) if params_m else None,
                "runs": len(members),
            }
        )
    return out


def best_runs(records: Sequence[Mapping[str, Any]], k: int = 10) -> list[Mapping[str, Any]]:
    """The ``k`` records with the highest IoU_100 (records without it are left out)."""
    ranked = [r for r in records if r.get("iou_100") is not None]
    return sorted(ranked, key=lambda r: r["iou_100"], reverse=True)[:k]


# ----------------------------------------------------------------------------------------------- plots


def _nice_ticks(lo: float, hi: float, count: int = 5) -> list[float]:
    """Round tick values inside [lo, hi] (steps 1, 2, 2.5 or 5 × 10^k, about ``count`` of them)."""
    if hi <= lo:
        hi = lo + 1.0
    raw = (hi - lo) / max(count, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = min((m * mag for m in (1, 2, 2.5, 5, 10)), key=lambda st: abs(math.log(st / raw)))
    first = math.ceil(lo / step - 1e-9)
    last = math.floor(hi / step + 1e-9)
    return [round(k * step, 10) for k in range(first, last + 1)]


#: Presentation attributes per SVG element class, so a plot looks right outside the page's CSS (notebooks).
_SVG_ATTRS = {
    "title": 'font-size="13" font-weight="600" text-anchor="middle"',
    "grid": 'stroke="#ececec"',
    "tick": 'font-size="11" fill="#555"',
    "frame": 'fill="none" stroke="#999"',
    "label": 'font-size="12" fill="#333" text-anchor="middle"',
    "line": 'fill="none" stroke-width="2"',
    "err": 'stroke-width="1.5"',
    "pt": 'stroke="#fff" stroke-width="1"',
    "empty": 'font-size="13" fill="#888" text-anchor="middle"',
}


def _cls(name: str) -> str:
    return f'class="{name}" {_SVG_ATTRS[name]}'


@dataclass
class _Frame:
    """Pixel mapping of one SVG chart: data (x, y) in the domain → (px, py), with the axes drawn around it."""

    x_domain: tuple[float, float]
    y_domain: tuple[float, float]
    width: int = 420
    height: int = 280
    left: int = 56
    right: int = 14
    top: int = 30
    bottom: int = 44
    x_ticks: list[float] = field(init=False)
    y_ticks: list[float] = field(init=False)

    def __post_init__(self) -> None:
        self.x_ticks = _nice_ticks(*self.x_domain, count=5)
        self.y_ticks = _nice_ticks(*self.y_domain, count=4)

    def px(self, x: float) -> float:
        lo, hi = self.x_domain
        return self.left + (x - lo) / (hi - lo) * (self.width - self.left - self.right)

    def py(self, y: float) -> float:
        lo, hi = self.y_domain
        return self.height - self.bottom - (y - lo) / (hi - lo) * (self.height - self.top - self.bottom)

    def axes(self, title: str, x_label: str, y_label: str) -> list[str]:
        x0, x1 = self.left, self.width - self.right
        y0, y1 = self.height - self.bottom, self.top
        out = [f'<text {_cls("title")} x="{self.width / 2:.0f}" y="18">{html.escape(title)}</text>']
        for t in self.y_ticks:
            y = self.py(t)
            out.append(f'<line {_cls("grid")} x1="{x0}" x2="{x1}" y1="{y:.1f}" y2="{y:.1f}"/>')
            out.append(f'<text {_cls("tick")} x="{x0 - 6}" y="{y + 4:.1f}" text-anchor="end">{t:g}</text>')
        for t in self.x_ticks:
            x = self.px(t)
            out.append(f'<line {_cls("grid")} x1="{x:.1f}" x2="{x:.1f}" y1="{y0}" y2="{y1}"/>')
            out.append(f'<text {_cls("tick")} x="{x:.1f}" y="{y0 + 16}" text-anchor="middle">{t:g}</text>')
        out.append(f'<rect {_cls("frame")} x="{x0}" y="{y1}" width="{x1 - x0}" height="{y0 - y1}"/>')
        out.append(
            f'<text {_cls("label")} x="{(x0 + x1) / 2:.0f}" y="{y0 + 36}">{html.escape(x_label)}</text>'
        )
        out.append(
            f'<text {_cls("label")} transform="translate(14 {(y0 + y1) / 2:.0f}) rotate(-90)">'
            f"{html.escape(y_label)}</text>"
        )
        return out


def _padded(values: Sequence[float], minimum_span: float) -> tuple[float, float]:
    lo, hi = min(values), max(values)
    if hi - lo < minimum_span:
        mid = (lo + hi) / 2
        lo, hi = mid - minimum_span / 2, mid + minimum_span / 2
    pad = 0.06 * (hi - lo)
    return lo - pad, hi + pad


def _svg(frame: _Frame, body: list[str], name: str, label: str) -> str:
    return (
        f'<svg class="plot" data-plot="{name}" xmlns="http://www.w3.org/2000/svg" role="img" font-family="sans-serif" '
        f'aria-label="{html.escape(label)}" width="{frame.width}" height="{frame.height}" '
        f'viewBox="0 0 {frame.width} {frame.height}">' + "".join(body) + "</svg>"
    )


def _colour(i: int) -> str:
    return _PALETTE[i % len(_PALETTE)]


def gamma_plot_svg(table: GammaTable, key: str = "iou_100") -> str:
    """An inline SVG line plot of one range's IoU (%) against γ, a line per configuration, ±std error bars."""
    if key not in IOU_KEYS:
        raise ValueError(f"gamma_plot_svg: key must be one of {IOU_KEYS}, got {key!r}")
    points = [
        (i, c, g, cell)
        for i, c in enumerate(table.configs)
        for g in table.gammas
        if isinstance(g, float) and (cell := table.cell(g, c, key)) is not None
    ]
    title = f"{RANGE_LABELS[key]} against focal-loss γ"
    if not points:
        frame = _Frame((0.0, 1.0), (0.0, 1.0), height=90)
        msg = f'<text {_cls("empty")} x="210" y="55">no runs with a recorded γ</text>'
        return _svg(
            frame, [f'<text {_cls("title")} x="210" y="18">{title}</text>', msg], f"gamma-{key}", title
        )
    xs = [g for _, _, g, _ in points]
    ys = [100 * (cell.mean + s * (cell.std or 0.0)) for *_, cell in points for s in (-1, 1)]
    frame = _Frame(_padded(xs, 1.0), _padded(ys, 2.0))
    body = frame.axes(title, "focal-loss γ", f"{RANGE_LABELS[key]} (%)")
    for i, c in enumerate(table.configs):
        series = sorted((g, cell) for j, _, g, cell in points if j == i)
        if not series:
            continue
        colour, label = _colour(i), html.escape(table.config_labels[c])
        path = " ".join(f"{frame.px(g):.1f},{frame.py(100 * cell.mean):.1f}" for g, cell in series)
        body.append(f'<polyline {_cls("line")} points="{path}" stroke="{colour}" data-series="{label}"/>')
        for g, cell in series:
            x, y = frame.px(g), frame.py(100 * cell.mean)
            if cell.std:
                lo, hi = frame.py(100 * (cell.mean - cell.std)), frame.py(100 * (cell.mean + cell.std))
                body.append(
                    f'<line {_cls("err")} x1="{x:.1f}" x2="{x:.1f}" y1="{lo:.1f}" y2="{hi:.1f}" stroke="{colour}"/>'
                )
            body.append(
                f'<circle {_cls("pt")} cx="{x:.1f}" cy="{y:.1f}" r="4" fill="{colour}" data-series="{label}" '
                f'data-gamma="{g:g}" data-iou="{cell.mean:.6f}" data-n="{cell.n}">'
                f"<title>{label}, γ={g:g}: {cell.percent()}</title></circle>"
            )
    return _svg(frame, body, f"gamma-{key}", title)


def efficiency_plot_svg(records: Sequence[Mapping[str, Any]]) -> str:
    """An inline SVG scatter of efficiency score against parameters (M), one point per run, coloured by config."""
    configs, shown = _configs_of(records)
    index = {c: i for i, c in enumerate(configs)}  # same order, hence colours, as the γ plots
    pts = [r for r in records if r.get("params_m") is not None and r.get("eff_score") is not None]
    title = "Efficiency score against parameters"
    if not pts:
        frame = _Frame((0.0, 1.0), (0.0, 1.0), height=90)
        msg = f'<text {_cls("empty")} x="210" y="55">no runs with params_m and iou_100</text>'
        return _svg(frame, [f'<text {_cls("title")} x="210" y="18">{title}</text>', msg], "efficiency", title)
    xs = [r["params_m"] for r in pts]
    ys = [r["eff_score"] for r in pts]
    # Anchored at zero: the score and the parameter count are ratios, their origin is meaningful.
    # The legend sits in its own rows under the axis label, where it can cover no point.
    legend_h = 18 * len(configs)
    frame = _Frame(
        (0.0, _padded(xs, 1.0)[1]),
        (0.0, _padded(ys, 0.5)[1]),
        width=560,
        height=320 + legend_h,
        bottom=44 + legend_h,
    )
    body = frame.axes(title, "parameters (M)", "100 · IoU_100 / params (M)")
    for i, c in enumerate(configs):
        y = frame.height - legend_h + 18 * i + 4
        body.append(f'<circle cx="{frame.left + 6}" cy="{y - 4}" r="4.5" fill="{_colour(i)}"/>')
        body.append(f'<text {_cls("tick")} x="{frame.left + 16}" y="{y}">{html.escape(" · ".join(c))}</text>')
    for r in pts:
        c = _config_key(r, shown)
        label = html.escape(" · ".join(c))
        x, y = frame.px(r["params_m"]), frame.py(r["eff_score"])
        body.append(
            f'<circle {_cls("pt")} cx="{x:.1f}" cy="{y:.1f}" r="4.5" fill="{_colour(index[c])}" '
            f'data-series="{label}" data-params="{r["params_m"]:.4f}" data-eff="{r["eff_score"]:.4f}">'
            f"<title>{label}, γ={_fmt(r.get('gamma'), 'g')}, seed {_fmt(r.get('seed'), '')}: "
            f"{r['eff_score']:.3f} at {r['params_m']:.2f} M</title></circle>"
        )
    return _svg(frame, body, "efficiency", title)


# ------------------------------------------------------------------------------------------------- HTML


def _fmt(value: Any, spec: str, scale: float = 1.0) -> str:
    if value is None:
        return "–"
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return format(value * scale if scale != 1.0 else value, spec)
    return str(value)


def _td(value: Any, spec: str = "", scale: float = 1.0) -> str:
    """A table cell whose data-v attribute carries the raw value, for sorting."""
    sort = "" if value is None else f' data-v="{html.escape(str(value * scale if scale != 1.0 else value))}"'
    return f"<td{sort}>{html.escape(_fmt(value, spec, scale))}</td>"


def _legend(table: GammaTable) -> str:
    items = "".join(
        # Inline styles: the legend also appears in notebooks, without the page's CSS.
        f'<span class="key" style="margin-right:18px"><i style="display:inline-block;width:12px;height:12px;'
        f'margin-right:6px;vertical-align:-1px;border-radius:2px;background:{_colour(i)}"></i>'
        f"{html.escape(table.config_labels[c])}</span>"
        for i, c in enumerate(table.configs)
    )
    return f'<div class="legend" style="margin:4px 0 8px;font-family:sans-serif">{items}</div>'


def gamma_plots_html(table: GammaTable) -> str:
    """A colour legend and the three IoU-against-γ plots (100, 50, 20 m) side by side, as an HTML fragment."""
    plots = "".join(gamma_plot_svg(table, k) for k in IOU_KEYS)
    return _legend(table) + f'<div class="plots" style="display:flex;flex-wrap:wrap;gap:12px">{plots}</div>'


def _gamma_table_html(table: GammaTable) -> str:
    best = {}
    for c in table.configs:
        for k in IOU_KEYS:
            means = [cell.mean for g in table.gammas if (cell := table.cell(g, c, k))]
            if means:
                best[(c, k)] = max(means)
    head1 = "".join(
        f'<th colspan="{len(IOU_KEYS)}">{html.escape(table.config_labels[c])}</th>' for c in table.configs
    )
    head2 = "".join(f"<th>{RANGE_LABELS[k]}</th>" for _ in table.configs for k in IOU_KEYS)
    rows = []
    for g in table.gammas:
        cells = []
        for c in table.configs:
            seeds = ", ".join(_fmt(s, "") for s in table.seeds.get((g, c), []))
            for k in IOU_KEYS:
                cell = table.cell(g, c, k)
                if cell is None:
                    cells.append('<td class="na">–</td>')
                    continue
                cls = ' class="best"' if math.isclose(cell.mean, best[(c, k)]) else ""
                cells.append(f'<td{cls} title="seeds: {html.escape(seeds)}">{cell.percent()}</td>')
        rows.append(
            f'<tr data-gamma="{html.escape(row_label(g))}"><th>{html.escape(row_label(g))}</th>{"".join(cells)}</tr>'
        )
    return (
        '<table class="gamma"><thead><tr><th rowspan="2">γ</th>'
        + head1
        + "</tr><tr>"
        + head2
        + "</tr></thead>"
        "<tbody>" + "".join(rows) + "</tbody></table>"
    )


def _efficiency_html(rows: list[dict[str, Any]]) -> str:
    body = "".join(
        f"<tr><td>{html.escape(r['config'])}</td>{_td(r['params_m'], '.2f')}<td>{html.escape(r['best_gamma'])}</td>"
        f'<td data-v="{r["iou_100"].mean}">{r["iou_100"].percent()}</td>{_td(r["eff_score"], ".3f")}'
        f"{_td(r['runs'], 'd')}</tr>"
        for r in rows
    )
    return (
        '<table class="sortable"><thead><tr><th>configuration</th><th>params (M)</th><th>best γ</th>'
        "<th>IoU_100 (%)</th><th>eff. score</th><th>runs</th></tr></thead><tbody>" + body + "</tbody></table>"
    )


_RUN_COLUMNS = (
    ("origin", "from", ""),
    ("experiment", "experiment", ""),
    ("sampler", "sampler", ""),
    ("backbone", "backbone", ""),
    ("loss", "loss", ""),
    ("gamma", "γ", "g"),
    ("seed", "seed", ""),
    ("stage", "stage", ""),
    ("iou_100", "IoU_100 (%)", ".2f"),
    ("iou_50", "IoU_50 (%)", ".2f"),
    ("iou_20", "IoU_20 (%)", ".2f"),
    ("params_m", "params (M)", ".2f"),
    ("eff_score", "eff. score", ".3f"),
    ("steps", "steps", ""),
    ("wall_time_s", "wall (s)", ".0f"),
)


def _runs_html(records: Sequence[Mapping[str, Any]], cls: str) -> str:
    head = "<th>#</th>" + "".join(f"<th>{html.escape(label)}</th>" for _, label, _ in _RUN_COLUMNS)
    head += "<th>run folder / trial</th>"
    rows = []
    for rank, r in enumerate(records, 1):
        cells = [f'<td data-v="{rank}">{rank}</td>']
        for key, _, spec in _RUN_COLUMNS:
            cells.append(_td(r.get(key), spec, 100.0 if key in IOU_KEYS else 1.0))
        where = str(r.get("source") if r.get("origin") == "trial" else r.get("run_dir"))
        short = where if len(where) <= 48 else "…" + where[-47:]
        cells.append(f'<td class="path" title="{html.escape(where)}">{html.escape(short)}</td>')
        rows.append(f'<tr class="{cls}">{"".join(cells)}</tr>')
    return (
        f'<table class="sortable runs"><thead><tr>{head}</tr></thead><tbody>{"".join(rows)}</tbody></table>'
    )


def _picture_data_uri(path: str, max_side: int = PICTURE_MAX_SIDE) -> str:
    """A PNG file, downscaled so its longer side is at most ``max_side``, as a data URI."""
    import cv2
    import numpy as np

    data = np.fromfile(path, dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise ValueError("not a readable image")
    scale = max_side / max(img.shape[:2])
    if scale < 1.0:
        size = (max(1, round(img.shape[1] * scale)), max(1, round(img.shape[0] * scale)))
        img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ValueError("PNG encoding failed")
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def _pictures_html(records: Sequence[Mapping[str, Any]], limit: int, issues: list[dict]) -> str:
    figures = []
    seen: set[str] = set()
    for r in records:
        pic = r.get("bev_picture")
        if not pic or pic in seen or len(figures) >= limit:
            continue
        seen.add(pic)
        try:
            uri = _picture_data_uri(pic)
        except (OSError, ValueError) as err:
            _note(issues, pic, f"BEV picture left out: {err}", kind="picture")
            continue
        caption = (
            f"{r.get('sampler') or '?'} · {r.get('backbone') or '?'}, γ={_fmt(r.get('gamma'), 'g')}, "
            f"seed {_fmt(r.get('seed'), '')}: IoU_100 {_fmt(r.get('iou_100'), '.2f', 100.0)} %"
        )
        figures.append(
            f'<figure><img class="bev" src="{uri}" alt="{html.escape(caption)}">'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>"
        )
    if not figures:
        return '<p class="empty">No BEV pictures recorded (metrics.json key <code>bev_picture</code>).</p>'
    legend = (
        "<p>Each picture (bev360.viz): input frame | ground truth | P(vehicle) | overlay of true positives "
        "(green), false positives (red) and misses (blue).</p>"
    )
    return legend + '<div class="pictures">' + "".join(figures) + "</div>"


def _issues_html(issues: Sequence[Mapping[str, Any]]) -> str:
    if not issues:
        return '<p class="ok">None: every file was read.</p>'
    rows = "".join(
        f'<tr class="issue"><td>{html.escape(i["kind"])}</td><td class="path">{html.escape(i["path"])}</td>'
        f"<td>{html.escape(i['reason'])}</td></tr>"
        for i in issues
    )
    return (
        '<table class="sortable issues"><thead><tr><th>what</th><th>file</th><th>reason</th></tr></thead>'
        f"<tbody>{rows}</tbody></table>"
    )


def _studies_html(studies: Sequence[Mapping[str, Any]]) -> str:
    if not studies:
        return ""
    rows = "".join(
        f'<tr><td>{html.escape(s["study"])}</td><td class="path">{html.escape(s["storage"])}</td>'
        f"<td>{html.escape(', '.join(s['directions']))}</td>{_td(s['n_trials'], 'd')}"
        + "".join(
            _td(s["states"].get(k, 0), "d") for k in ("COMPLETE", "PRUNED", "FAIL", "RUNNING", "WAITING")
        )
        + f"{_td(s['reported'], 'd')}</tr>"
        for s in studies
    )
    return (
        "<h3>Studies</h3>"
        '<table class="sortable studies"><thead><tr><th>study</th><th>storage</th><th>direction</th><th>trials</th>'
        "<th>complete</th><th>pruned</th><th>failed</th><th>running</th><th>waiting</th><th>shown</th></tr>"
        f"</thead><tbody>{rows}</tbody></table>"
    )


_CSS = """
body{font:14px/1.45 system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:24px auto;max-width:1340px;
color:#1d1d1f;padding:0 16px}
h1{font-size:24px;margin:0 0 4px}h2{font-size:19px;margin:32px 0 8px;border-bottom:1px solid #ddd;padding-bottom:4px}
h3{font-size:15px;margin:18px 0 6px}.meta{color:#555;margin:0 0 12px}.summary span{margin-right:18px}
.summary b{font-size:16px}table{border-collapse:collapse;margin:6px 0 12px;font-variant-numeric:tabular-nums}
th,td{border:1px solid #d6d6d6;padding:3px 8px;text-align:right;white-space:nowrap}
thead th{background:#f2f4f7;text-align:center}tbody th{background:#fafafa}td.path{text-align:left;
white-space:normal;word-break:break-all;font-size:12px;color:#444}td.best{font-weight:700;background:#eef6ee}
td.na{color:#aaa;text-align:center}.runs td.path{white-space:nowrap;word-break:normal}table.runs{font-size:12px}.sortable th{cursor:pointer}.scroll{overflow-x:auto}
.plots{display:flex;flex-wrap:wrap;gap:12px}svg.plot{background:#fff;border:1px solid #e3e3e3}

.pictures{display:flex;flex-wrap:wrap;gap:14px}
figure{margin:0;width:270px}figure img{width:256px;height:auto;image-rendering:pixelated;border:1px solid #ccc}
figcaption{font-size:12px;color:#444}.empty,.ok{color:#666}tr.issue td{background:#fff6f0;text-align:left}.note{color:#555;
font-size:13px}
"""

# Click a header to sort a table; sets data-ready on <body> once it ran (the browser test checks it).
_SCRIPT = """
(function () {
  function key(td) {
    var v = td.getAttribute('data-v');
    if (v === null) return [1, td.textContent];
    var n = parseFloat(v);
    return isNaN(n) ? [1, v] : [0, n];
  }
  document.querySelectorAll('table.sortable').forEach(function (table) {
    table.querySelectorAll('thead th').forEach(function (th, col) {
      th.addEventListener('click', function () {
        var body = table.tBodies[0], rows = Array.prototype.slice.call(body.rows);
        var dir = th.getAttribute('data-dir') === 'desc' ? 1 : -1;
        th.setAttribute('data-dir', dir === 1 ? 'asc' : 'desc');
        rows.sort(function (a, b) {
          var x = key(a.cells[col]), y = key(b.cells[col]);
          if (x[0] !== y[0]) return x[0] - y[0];
          return (x[1] < y[1] ? -1 : x[1] > y[1] ? 1 : 0) * dir;
        });
        rows.forEach(function (r) { body.appendChild(r); });
      });
    });
  });
  document.body.setAttribute('data-ready', '1');
})();
"""


def _protocol_note(records: Sequence[Mapping[str, Any]]) -> str:
    def values(key: str) -> str:
        found = sorted({str(r[key]) for r in records if r.get(key) is not None})
        unknown = sum(1 for r in records if r.get(key) is None)
        return ", ".join(found or ["not recorded"]) + (f" ({unknown} without)" if found and unknown else "")

    return (
        f'<p class="note">Stage: {html.escape(values("stage"))}; compat: {html.escape(values("compat"))}. '
        "IoU is the dataset-level ΣI/ΣU on centred squares of side 100 / 50 / 20 m, in percent; mean ± sample "
        "std over runs that differ only in seed (n = runs). Bold: best γ of each column.</p>"
    )


def render_html(
    runs: Sequence[dict],
    trials: Sequence[dict],
    out: str | Path,
    *,
    studies: Sequence[Mapping[str, Any]] = (),
    issues: Sequence[Mapping[str, Any]] = (),
    top_k: int = 10,
    max_pictures: int = 6,
    title: str = "bev360 — IoU per range",
) -> Path:
    """Write the self-contained report page for ``runs`` and Optuna ``trials`` to ``out``; returns its path."""
    out = Path(out)
    issues = [dict(i) for i in issues]
    records = unique_records(runs, trials)
    table = gamma_table(records)
    top = best_runs(records, top_k)
    top_ids = {id(r) for r in top}
    pictures = _pictures_html(top + [r for r in records if id(r) not in top_ids], max_pictures, issues)
    missing = [r for r in records if r.get("bev_picture_missing")]
    for r in missing:
        issues.append(
            {
                "path": str(r["source"]),
                "reason": f"bev_picture {r['bev_picture_missing']} not found",
                "kind": "picture",
            }
        )
    n_skipped = sum(1 for i in issues if i["kind"] == "skipped")
    generated = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    summary = (
        f'<p class="summary"><span><b data-count="runs">{len(runs)}</b> runs</span>'
        f'<span><b data-count="trials">{len(trials)}</b> Optuna trials</span>'
        f'<span><b data-count="configs">{len(table.configs)}</b> configurations</span>'
        f'<span><b data-count="skipped">{n_skipped}</b> skipped files</span></p>'
    )
    if records:
        gamma_section = (
            _protocol_note(records) + gamma_plots_html(table) + f'<div class="scroll">{table.to_html()}</div>'
        )

        eff_section = (
            '<p class="note">100 · IoU_100 / parameters in millions, per run; the table takes each configuration'
            "'s best γ. Inside one γ sweep the score ranks runs exactly like IoU_100 (same parameters), so "
            "compare it across samplers and backbones.</p>"
            f'<div class="plots">{efficiency_plot_svg(records)}</div>{_efficiency_html(efficiency_table(records))}'
        )
        best_section = f'<div class="scroll">{_runs_html(top, "best")}</div>'
    else:
        empty = '<p class="empty">No runs found.</p>'
        gamma_section = eff_section = best_section = empty
    trials_section = _studies_html(studies)
    if trials:
        trials_section += f'<h3>Complete trials</h3><div class="scroll">{_runs_html(trials, "trial")}</div>'
    elif not studies:
        trials_section = (
            '<p class="empty">No Optuna study given (<code>--study NAME --storage URL</code>).</p>'
        )
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">
<title>{html.escape(title)}</title><style>{_CSS}</style></head>
<body>
<h1>{html.escape(title)}</h1>
<p class="meta">Built {generated} from {len(runs)} metrics.json files and {len(studies)} Optuna studies.</p>
{summary}
<h2 id="gamma">IoU per range against focal-loss γ (Table II)</h2>
{gamma_section}
<h2 id="efficiency">Efficiency score against parameters (Table III)</h2>
{eff_section}
<h2 id="best">Best runs by IoU_100 (top {top_k})</h2>
{best_section}
<h2 id="pictures">Sample BEV pictures</h2>
{pictures}
<h2 id="trials">Optuna trials</h2>
{trials_section}
<h2 id="skipped">Skipped and corrected files, failed trials</h2>
{_issues_html(issues)}
<script>{_SCRIPT}</script>
</body></html>
"""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(page, encoding="utf-8")
    return out


# -------------------------------------------------------------------------------------------------- CLI


def _study_sources(studies: Sequence[str], storages: Sequence[str]) -> list[tuple[str, str | None]]:
    """Pair --study and --storage options into (storage, study name or None for all studies)."""
    if not storages:
        return [(str(DEFAULT_OPTUNA_DIR / f"{name}.db"), name) for name in studies]
    if not studies:
        return [(s, None) for s in storages]
    if len(storages) == 1:
        return [(storages[0], name) for name in studies]
    if len(storages) == len(studies):
        return list(zip(storages, studies))
    raise ValueError(
        f"got {len(studies)} --study and {len(storages)} --storage options; give one storage for all studies, "
        "one per study, or storages alone (every study in each)"
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: collect runs and trials, write the HTML report, print where it went."""
    parser = argparse.ArgumentParser(prog="python -m bev360.report", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "runs_dirs",
        nargs="*",
        metavar="RUNS_DIR",
        help=f"folders searched for metrics.json (default {DEFAULT_RUNS_DIR}/)",
    )
    parser.add_argument("--study", action="append", default=[], help="Optuna study name (repeatable)")
    parser.add_argument(
        "--storage",
        action="append",
        default=[],
        help=f"Optuna storage URL or SQLite file (repeatable; default {DEFAULT_OPTUNA_DIR}/<study>.db)",
    )
    parser.add_argument(
        "--out", default="reports/index.html", help="HTML file to write (default %(default)s)"
    )
    parser.add_argument("--top-k", type=int, default=10, help="best runs listed (default %(default)s)")
    parser.add_argument("--title", default="bev360 — IoU per range")
    args = parser.parse_args(argv)

    issues: list[dict] = []
    runs_dirs = args.runs_dirs
    if not runs_dirs:
        if not Path(DEFAULT_RUNS_DIR).is_dir() and (args.study or args.storage):
            runs_dirs = []  # only the sweep was asked for
        else:
            runs_dirs = [DEFAULT_RUNS_DIR]
    try:
        sources = _study_sources(args.study, args.storage)
        runs = collect_runs(runs_dirs, issues) if runs_dirs else []
        trials: list[dict] = []
        studies: list[dict] = []
        for storage, name in sources:
            t, s = collect_studies(storage, name, issues)
            trials += t
            studies += s
    except (FileNotFoundError, KeyError, ValueError) as err:
        parser.error(str(err.args[0]) if isinstance(err, KeyError) else str(err))
    path = render_html(
        runs, trials, args.out, studies=studies, issues=issues, top_k=args.top_k, title=args.title
    )
    skipped = sum(1 for i in issues if i["kind"] == "skipped")
    print(f"report: {path} ({len(runs)} runs, {len(trials)} trials, {skipped} skipped files)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

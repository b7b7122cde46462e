"""The report page and its HTML fragments, rendered from the Jinja2 templates in ``templates/`` with
autoescape on: every value from a run record or a study is escaped, only the figures' SVG (Matplotlib's
output) and the pictures' data URIs go in as they are.

Each BEV picture shows as a small thumbnail (``PICTURE_MAX_SIDE``) wrapped in a link to the picture file itself,
full size, as a data URI too, so the page stays one offline file; a click opens it in a new tab (the page's
script hands it to the browser as a Blob URL, since browsers refuse to open ``data:`` links as pages)."""

from __future__ import annotations

import base64
import functools
import math
from collections.abc import Mapping, Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import jinja2
from markupsafe import Markup

from bev360.report.plots import efficiency_plot_svg, gamma_plot_svg
from bev360.report.records import IOU_KEYS, note, unique_records
from bev360.report.tables import (
    RANGE_LABELS,
    STAGE_SECTIONS,
    GammaTable,
    best_runs,
    efficiency_table,
    gamma_table,
    row_label,
)

PICTURE_MAX_SIDE = 256
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
DEFAULT_TITLE = "bev360 — IoU per range"
#: (record key, column heading, format spec) of the best-runs and trials tables.
RUN_COLUMNS = (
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
#: Trial states counted in the studies table, in its column order.
STUDY_STATES = ("COMPLETE", "PRUNED", "FAIL", "RUNNING", "WAITING")


def _scaled(value: Any, scale: float) -> Any:
    if isinstance(value, (int, float)) and not isinstance(value, bool) and scale != 1.0:
        return value * scale
    return value


def fmt(value: Any, spec: str = "", scale: float = 1.0) -> str:
    """A value as a table shows it: numbers by ``spec`` (times ``scale``), None as ``–``."""
    if value is None:
        return "–"
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return format(_scaled(value, scale), spec)
    return str(value)


def sort_value(value: Any, scale: float = 1.0) -> str:
    """The raw value a sortable table's ``data-v`` attribute carries."""
    return str(_scaled(value, scale))


def short_path(text: str, limit: int = 48) -> str:
    """A path cut to its last ``limit`` characters, so the runs table stays narrow (the full one is the title)."""
    return text if len(text) <= limit else "…" + text[-(limit - 1) :]


@functools.cache
def environment() -> jinja2.Environment:
    """The Jinja2 environment of the report templates (package data), autoescaping everything."""
    env = jinja2.Environment(
        loader=jinja2.PackageLoader("bev360.report", "templates"),
        autoescape=True,
        undefined=jinja2.StrictUndefined,  # a misspelt name fails the render instead of printing nothing
        trim_blocks=True,
        lstrip_blocks=True,
    )
    env.filters.update(fmt=fmt, sort_value=sort_value, short_path=short_path)
    env.globals.update(
        IOU_KEYS=IOU_KEYS, RANGE_LABELS=RANGE_LABELS, RUN_COLUMNS=RUN_COLUMNS, STUDY_STATES=STUDY_STATES
    )
    return env


def _macro(name: str, *args: Any) -> Markup:
    """Render one macro of ``fragments.html.j2``."""
    return Markup(getattr(environment().get_template("fragments.html.j2").module, name)(*args))


def gamma_table_html(table: GammaTable) -> Markup:
    """Table II as an HTML <table>: two header rows (configuration, range), the best γ of each column bold."""
    best = {(c, k): table.best(c, k) for c in table.configs for k in IOU_KEYS}
    rows = []
    for g in table.gammas:
        cells = []
        for c in table.configs:
            seeds = ", ".join(fmt(s) for s in table.seeds.get((g, c), []))
            for k in IOU_KEYS:
                cell = table.cell(g, c, k)
                is_best = cell is not None and math.isclose(cell.mean, best[(c, k)] or 0.0)
                cells.append({"cell": cell, "best": is_best, "seeds": seeds})
        rows.append({"label": row_label(g), "cells": cells})
    return _macro("gamma_table", [table.config_labels[c] for c in table.configs], rows)


def stages_table_html(table: GammaTable) -> Markup:
    """The ``val`` and ``test`` sections of the records side by side per grid point (configuration × γ), with the
    seeds each point holds."""
    rows = []
    for g, c in table.points():
        cells = [table.stage_cell(g, c, stage, k) for stage in STAGE_SECTIONS for k in IOU_KEYS]
        rows.append(
            {
                "config": table.config_labels[c],
                "gamma": row_label(g),
                "seeds": [fmt(s) for s in table.seeds[(g, c)]],
                "cells": cells,
            }
        )
    return _macro("stages_table", STAGE_SECTIONS, rows)


def gamma_plots_html(table: GammaTable) -> Markup:
    """The three IoU-against-γ plots (100, 50, 20 m) side by side, as an HTML fragment."""
    return _macro("plots", [gamma_plot_svg(table, k) for k in IOU_KEYS])


def picture_data_uri(path: str, max_side: int = PICTURE_MAX_SIDE) -> str:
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


def picture_full_uri(path: str) -> tuple[str, tuple[int, int]]:
    """A picture file at full size as a data URI (a PNG's own bytes, any other format re-encoded as PNG) and its
    size (W, H) in pixels."""
    import cv2
    import numpy as np

    data = np.fromfile(path, dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise ValueError("not a readable image")
    if data[:8].tobytes() != _PNG_SIGNATURE:
        ok, buf = cv2.imencode(".png", img)
        if not ok:
            raise ValueError("PNG encoding failed")
        data = buf
    size = (int(img.shape[1]), int(img.shape[0]))
    return "data:image/png;base64," + base64.b64encode(data.tobytes()).decode("ascii"), size


def _pictures(
    records: Sequence[Mapping[str, Any]], limit: int, issues: list[dict[str, Any]]
) -> list[dict[str, Any]]:
    """Up to ``limit`` distinct BEV pictures as ``{uri, full, size, caption}`` (thumbnail, full-size data URI,
    full size (W, H)); unreadable ones are listed in ``issues``."""
    figures: list[dict[str, Any]] = []
    seen: set[str] = set()
    for r in records:
        pic = r.get("bev_picture")
        if not pic or pic in seen or len(figures) >= limit:
            continue
        seen.add(pic)
        try:
            uri = picture_data_uri(pic)
            full, size = picture_full_uri(pic)
        except (OSError, ValueError) as err:
            note(issues, pic, f"BEV picture left out: {err}", kind="picture")
            continue
        caption = (
            f"{r.get('sampler') or '?'} · {r.get('backbone') or '?'}, γ={fmt(r.get('gamma'), 'g')}, "
            f"seed {fmt(r.get('seed'))}: IoU_100 {fmt(r.get('iou_100'), '.2f', 100.0)} %"
        )
        figures.append({"uri": uri, "full": full, "size": size, "caption": caption})
    return figures


def _recorded(records: Sequence[Mapping[str, Any]], key: str) -> str:
    """The values of ``key`` over the records, and how many lack it: ``val, test (3 without)``."""
    found = sorted({str(r[key]) for r in records if r.get(key) is not None})
    unknown = sum(1 for r in records if r.get(key) is None)
    return ", ".join(found or ["not recorded"]) + (f" ({unknown} without)" if found and unknown else "")


def count_trials(trials: Sequence[Mapping[str, Any]]) -> int:
    """How many trials the trial records are: a trial run over several seeds gives one record per seed."""
    return len({(t.get("storage"), t.get("study"), t.get("trial")) for t in trials})


def _where(record: Mapping[str, Any]) -> str:
    return str(record.get("source") if record.get("origin") == "trial" else record.get("run_dir"))


def render_html(
    runs: Sequence[dict],
    trials: Sequence[dict],
    out: str | Path,
    *,
    studies: Sequence[Mapping[str, Any]] = (),
    issues: Sequence[Mapping[str, Any]] = (),
    top_k: int = 10,
    max_pictures: int = 6,
    title: str = DEFAULT_TITLE,
) -> Path:
    """Write the self-contained report page for ``runs`` and Optuna ``trials`` to ``out``; returns its path."""
    out = Path(out)
    issue_list: list[dict[str, Any]] = [dict(i) for i in issues]
    records = unique_records(runs, trials)
    table = gamma_table(records)  # built once: it warns once for each repeated seed, which the page lists too
    issue_list += [dict(d) for d in table.duplicates]
    top = best_runs(records, top_k)
    top_ids = {id(r) for r in top}
    pictures = _pictures(top + [r for r in records if id(r) not in top_ids], max_pictures, issue_list)
    for r in records:
        if r.get("bev_picture_missing"):
            issue_list.append(
                {
                    "path": str(r["source"]),
                    "reason": f"bev_picture {r['bev_picture_missing']} not found",
                    "kind": "picture",
                }
            )
    page = (
        environment()
        .get_template("page.html.j2")
        .render(
            title=title,
            generated=datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            n_runs=len(runs),
            n_trials=count_trials(trials),
            n_configs=len(table.configs),
            n_skipped=sum(1 for i in issue_list if i["kind"] == "skipped"),
            studies=studies,
            has_records=bool(records),
            stages=_recorded(records, "stage"),
            compats=_recorded(records, "compat"),
            gamma_plots=gamma_plots_html(table) if records else None,
            gamma_table=gamma_table_html(table) if records else None,
            stages_table=stages_table_html(table) if records else None,
            efficiency_plot=efficiency_plot_svg(records) if records else None,
            efficiency_rows=efficiency_table(records, table),
            top_k=top_k,
            best=[dict(r, where=_where(r)) for r in top],
            trials=[dict(r, where=_where(r)) for r in trials],
            pictures=pictures,
            issues=issue_list,
        )
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(page, encoding="utf-8")
    return out

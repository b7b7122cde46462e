"""The report's tables as data: Table II (IoU per range against γ, mean ± std and the 95 % interval over seeds,
with validation beside test per grid point), Table III (the efficiency score at each configuration's best γ) and
the best runs. Turning them into HTML is ``page``'s job."""

from __future__ import annotations

import math
import statistics
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from bev360.report.records import IOU_KEYS, efficiency

#: The confidence of the interval each cell gives for the mean over seeds (Student t, n − 1 degrees of freedom).
CONFIDENCE = 0.95
#: The record sections shown side by side per grid point (``val`` and ``test`` metrics of ``metrics.json``).
STAGE_SECTIONS = ("val", "test")
RANGE_LABELS = {"iou_100": "IoU_100", "iou_50": "IoU_50", "iou_20": "IoU_20"}
#: Fields that tell configurations apart in the tables; the last three only label a column when they vary.
CONFIG_FIELDS = ("sampler", "backbone", "experiment", "stage", "compat")


@dataclass(frozen=True)
class Cell:
    """Mean and sample standard deviation (None for a single run) of one metric over repeated runs, and the
    half-width of the :data:`CONFIDENCE` interval of the mean (Student t with n − 1 degrees of freedom: a few
    seeds give a wide interval, which is the point; None for a single run)."""

    mean: float
    std: float | None
    n: int
    ci: float | None = None

    @classmethod
    def of(cls, values: Sequence[float]) -> Cell:
        """Aggregate the given values."""
        from scipy import stats  # loaded with the first aggregate, not with every import of the report

        n = len(values)
        std = statistics.stdev(values) if n > 1 else None
        ci = None if std is None else float(stats.t.ppf(0.5 + CONFIDENCE / 2, n - 1)) * std / math.sqrt(n)
        return cls(statistics.fmean(values), std, n, ci)

    def interval(self) -> tuple[float, float] | None:
        """The :data:`CONFIDENCE` interval of the mean as (low, high), or None for a single run."""
        return None if self.ci is None else (self.mean - self.ci, self.mean + self.ci)

    def percent(self) -> str:
        """``41.23 ± 0.52`` in percent (IoU) with the count when more than one run."""
        text = f"{100 * self.mean:.2f}"
        if self.std is not None:
            text += f" ± {100 * self.std:.2f}"
        return text + (f" (n={self.n})" if self.n > 1 else "")

    def interval_percent(self) -> str:
        """The interval in percent, ``[40.05, 42.41]``, or an empty string for a single run."""
        bounds = self.interval()
        return "" if bounds is None else f"[{100 * bounds[0]:.2f}, {100 * bounds[1]:.2f}]"

    def summary(self) -> str:
        """:meth:`percent` followed by the interval: ``41.23 ± 0.52 (n=3) [40.05, 42.41]``."""
        return f"{self.percent()} {self.interval_percent()}".rstrip()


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


def config_key(r: Mapping[str, Any], shown: Sequence[str]) -> tuple:
    """The configuration a record belongs to: its values of the ``shown`` fields, ``?`` where unset."""
    return tuple(str(r.get(f) or "?") for f in shown)


def configs_of(records: Sequence[Mapping[str, Any]]) -> tuple[list[tuple], tuple[str, ...]]:
    """Distinct configurations (tuples over the shown fields), sorted, and the fields shown."""
    shown = _shown_fields(records)
    return sorted({config_key(r, shown) for r in records}), shown


def config_label(config: tuple) -> str:
    """How a configuration is named in tables, legends and captions: ``dense · resnet101``."""
    return " · ".join(config)


@dataclass
class GammaTable:
    """The paper's Table II: one row per γ, one column per configuration × range, mean ± std over seeds."""

    configs: list[tuple]
    config_labels: dict[tuple, str]
    gammas: list[float | str]
    fields: tuple[str, ...] = CONFIG_FIELDS[:2]  # what each configuration tuple holds
    cells: dict[tuple, Cell] = field(default_factory=dict)  # (γ row, config, iou key) → Cell
    seeds: dict[tuple, list] = field(default_factory=dict)  # (γ row, config) → seeds of the runs
    #: (γ row, config, "val" or "test", iou key) → Cell, from the records' ``val`` / ``test`` sections
    stage_cells: dict[tuple, Cell] = field(default_factory=dict)

    def cell(self, gamma: float | str, config: tuple, key: str) -> Cell | None:
        """The aggregate for one γ row, configuration and range, or None when no run has it."""
        return self.cells.get((gamma, config, key))

    def stage_cell(self, gamma: float | str, config: tuple, stage: str, key: str) -> Cell | None:
        """The aggregate of one grid point's ``stage`` section (``val`` or ``test``) for one range, or None."""
        return self.stage_cells.get((gamma, config, stage, key))

    def points(self) -> list[tuple[float | str, tuple]]:
        """The grid points with runs, (γ row, configuration), by configuration then γ."""
        return [(g, c) for c in self.configs for g in self.gammas if (g, c) in self.seeds]

    def best(self, config: tuple, key: str) -> float | None:
        """The highest mean of one configuration and range over the γ rows, or None without runs."""
        means = [cell.mean for g in self.gammas if (cell := self.cell(g, config, key))]
        return max(means) if means else None

    def columns(self) -> list[str]:
        """Flat column names ``<sampler · backbone> <IoU_range>`` after ``γ``."""
        return ["γ"] + [f"{self.config_labels[c]} {RANGE_LABELS[k]}" for c in self.configs for k in IOU_KEYS]

    def rows(self) -> list[dict[str, Any]]:
        """One dict per γ row: ``γ`` and, per column, ``{"mean", "std", "n", "ci"}`` or None."""
        out = []
        for g in self.gammas:
            row: dict[str, Any] = {"γ": row_label(g)}
            for c in self.configs:
                for k in IOU_KEYS:
                    cell = self.cell(g, c, k)
                    row[f"{self.config_labels[c]} {RANGE_LABELS[k]}"] = (
                        None
                        if cell is None
                        else {"mean": cell.mean, "std": cell.std, "n": cell.n, "ci": cell.interval()}
                    )
            out.append(row)
        return out

    def to_text(self) -> str:
        """The table as aligned plain text, IoU in percent."""
        header = self.columns()
        body = [
            [row_label(g)]
            + [
                (cell.summary() if (cell := self.cell(g, c, k)) else "–")
                for c in self.configs
                for k in IOU_KEYS
            ]
            for g in self.gammas
        ]
        widths = [max(len(line[i]) for line in [header, *body]) for i in range(len(header))]
        lines = ["  ".join(text.rjust(w) for text, w in zip(line, widths)) for line in [header, *body]]
        return (
            f"IoU (%) per range against focal-loss γ, mean ± std (n) [{100 * CONFIDENCE:g} % interval]\n"
            + "\n".join(lines)
        )

    def stages_text(self) -> str:
        """Validation beside test per grid point, as aligned plain text, IoU in percent."""
        header = ["configuration", "γ", "seeds"] + [
            f"{stage} {RANGE_LABELS[k]}" for stage in STAGE_SECTIONS for k in IOU_KEYS
        ]
        body = [
            [self.config_labels[c], row_label(g), ", ".join(str(s) for s in self.seeds[(g, c)])]
            + [
                (cell.summary() if (cell := self.stage_cell(g, c, stage, k)) else "–")
                for stage in STAGE_SECTIONS
                for k in IOU_KEYS
            ]
            for g, c in self.points()
        ]
        widths = [max(len(line[i]) for line in [header, *body]) for i in range(len(header))]
        lines = ["  ".join(text.rjust(w) for text, w in zip(line, widths)) for line in [header, *body]]
        return "IoU (%) of the val and test sections per grid point\n" + "\n".join(lines)

    def __repr__(self) -> str:
        return self.to_text()

    def to_html(self) -> str:
        """The table as an HTML <table> (two header rows: configuration, range)."""
        # Imported here: the page module renders tables, so it imports this one.
        from bev360.report.page import gamma_table_html

        return gamma_table_html(self)

    def _repr_html_(self) -> str:
        return self.to_html()


def gamma_table(runs: Sequence[Mapping[str, Any]]) -> GammaTable:
    """Aggregate runs into Table II: rows γ (then ``bce``, ``?``), columns configuration × IoU range."""
    configs, shown = configs_of(runs)
    groups: dict[tuple, list[Mapping[str, Any]]] = {}
    for r in runs:
        groups.setdefault((_row_key(r), config_key(r, shown)), []).append(r)
    table = GammaTable(
        configs=configs,
        config_labels={c: config_label(c) for c in configs},
        gammas=sorted({g for g, _ in groups}, key=_row_order),
        fields=shown,
    )
    for (g, c), members in groups.items():
        table.seeds[(g, c)] = [m.get("seed") for m in members]
        for k in IOU_KEYS:
            values = [m[k] for m in members if m.get(k) is not None]
            if values:
                table.cells[(g, c, k)] = Cell.of(values)
            for stage in STAGE_SECTIONS:
                # Each run's own section of that stage (empty when the stage did not run, or for a trial whose
                # run record was not read).
                values = [m[stage][k] for m in members if k in (m.get(stage) or {})]
                if values:
                    table.stage_cells[(g, c, stage, k)] = Cell.of(values)
    return table


def efficiency_table(runs: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The paper's Table III: per configuration its parameters, best γ row by mean IoU_100, and efficiency score."""
    table = gamma_table(runs)
    out = []
    for c in table.configs:
        members = [r for r in runs if config_key(r, table.fields) == c]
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

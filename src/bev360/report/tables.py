"""The report's tables as data: Table II (IoU per range against γ, mean ± std and the 95 % interval over seeds,
with validation beside test per grid point), Table III (the efficiency score at each configuration's best γ) and
the best runs. Turning them into HTML is ``page``'s job.

Which records are seeds of one another: records are averaged only when every field but the seed is equal — the
per-run outputs (:data:`PER_RUN_FIELDS`: IoUs, wall time, paths, git revision, timestamps, run ids) left aside,
and null a value of its own, so a field null on some records and set on others splits them. An eval of a
checkpoint (``kind: eval``, or for older records one that names a ``train_seed``) is never a seed of a training
run: evals are grouped only with evals of the same configuration, by the seed that trained them. Two records of
one group with the same seed are one result recorded twice: a ``ReportWarning`` names both and the group counts
it once. The rows are the loss: the focal-loss γ (the table's axis), or ``loss=<name>`` for any other loss.
"""

from __future__ import annotations

import json
import math
import statistics
import warnings
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

from bev360.record import RunRecord, run_kind
from bev360.report.records import IOU_KEYS, ReportWarning, efficiency

#: The confidence of the interval each cell gives for the mean over seeds (Student t, n − 1 degrees of freedom).
CONFIDENCE = 0.95
#: The record sections shown side by side per grid point (``val`` and ``test`` metrics of ``metrics.json``).
STAGE_SECTIONS = ("val", "test")
RANGE_LABELS = {"iou_100": "IoU_100", "iou_50": "IoU_50", "iou_20": "IoU_20"}
#: Fields that name a configuration first: sampler and backbone always, the others (and every further field
#: that tells configurations apart) only where their values differ.
CONFIG_FIELDS = ("sampler", "backbone", "kind", "experiment", "stage", "compat")
#: The loss whose γ the rows and the plots' x axis are; any other loss gets rows ``loss=<name>``.
GAMMA_LOSS = "focal"
#: The fields a row stands for, left out of the configuration columns.
ROW_FIELDS = ("loss", "gamma")
#: The seeds of a run (training, and an eval's own), which tell replicates apart instead of configurations.
SEED_FIELDS = frozenset({"seed", "train_seed"})
#: What differs from run to run by nature and never makes two configurations: results, provenance, paths, and
#: what the report's readers add (where a record came from).
PER_RUN_FIELDS = frozenset(
    {
        "schema_version",
        "iou_100",
        "iou_50",
        "iou_20",
        "eff_score",
        "val",
        "test",
        "wall_time_s",
        "git_rev",
        "task_name",
        "output_dir",
        "run_dir",
        "ckpt_path",
        "checkpoint",
        "best_checkpoint",
        "evaluated_ckpt",
        "metrics_json",
        "bev_picture",
        "bev_picture_missing",
        "origin",
        "source",
        "study",
        "storage",
        "trial",
        "value",
        "trial_value",
        "bev360_version",
        "resumed_from",
        "timestamp",
        "hostname",
    }
)
#: Name endings of further per-run keys (paths, timestamps, ids, durations) a newer writer may add.
PER_RUN_SUFFIXES = ("_path", "_dir", "_ckpt", "_file", "_at", "_id", "_time_s")
#: The record's fields in schema order: how configuration labels list the fields after ``CONFIG_FIELDS``.
RECORD_FIELD_ORDER = tuple(f.name for f in fields(RunRecord))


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


def _canonical(value: Any) -> Any:
    """``value`` as a comparable, hashable form: floats to 6 significant digits (a parameter count in millions
    printed two ways is one value), lists and objects as sorted JSON text; None stays None, a value of its own."""
    if isinstance(value, float) and math.isfinite(value):
        return float(f"{value:.6g}")
    if isinstance(value, (list, tuple, dict)):
        return json.dumps(_plain_json(value), sort_keys=True, separators=(",", ":"), default=str)
    return value


def _plain_json(value: Any) -> Any:
    if isinstance(value, float) and math.isfinite(value):
        return float(f"{value:.6g}")
    if isinstance(value, (list, tuple)):
        return [_plain_json(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain_json(v) for k, v in value.items()}
    return value


def _per_run(name: str) -> bool:
    """Whether ``name`` is a per-run output or provenance (never tells configurations apart)."""
    return name in PER_RUN_FIELDS or name in SEED_FIELDS or name.endswith(PER_RUN_SUFFIXES)


def compared_value(r: Mapping[str, Any], name: str) -> Any:
    """The value of field ``name`` that configurations are compared by (canonical; a missing key is null; the
    kind inferred for records older than the ``kind`` field)."""
    return _canonical(run_kind(r) if name == "kind" else r.get(name))


def replicate_seed(r: Mapping[str, Any]) -> Any:
    """The seed that makes a record one replicate of its configuration: the training seed (``train_seed`` for an
    eval, whose own ``seed`` only seeds the evaluation)."""
    return r.get("train_seed") if run_kind(r) == "eval" else r.get("seed")


def _row_key(r: Mapping[str, Any], gamma_varies: Collection[Any]) -> float | str:
    """The Table II row of a record: its γ for the focal loss (the table's axis), else ``loss=<name>``, with
    ``γ=<value>`` where γ takes several values among that loss's records (``gamma_varies``)."""
    loss, gamma = r.get("loss"), r.get("gamma")
    if loss == GAMMA_LOSS and gamma is not None:
        return round(float(gamma), 6)
    if loss is None and gamma is None:
        return "?"
    label = f"loss={'?' if loss is None else loss}"
    if loss == GAMMA_LOSS or loss is None or loss in gamma_varies:
        label += f" γ={'?' if gamma is None else format(float(gamma), 'g')}"
    return label


def _row_keys(records: Sequence[Mapping[str, Any]]) -> list[float | str]:
    """The row of each record (see ``_row_key``)."""
    gammas: dict[Any, set] = {}
    for r in records:
        gammas.setdefault(r.get("loss"), set()).add(_canonical(r.get("gamma")))
    varies = {loss for loss, values in gammas.items() if len(values) > 1}
    return [_row_key(r, varies) for r in records]


def _row_order(key: float | str) -> tuple:
    return (0, key, "") if isinstance(key, float) else (1, 0.0, key)


def row_label(key: float | str) -> str:
    """How a Table II row is named: the focal-loss γ value, ``loss=<name>`` (``γ=`` where it varies), or ``?``."""
    return f"{key:g}" if isinstance(key, float) else key


def _candidate_fields(records: Sequence[Mapping[str, Any]]) -> list[str]:
    """Every field of the records that may tell configurations apart, in label order."""
    names = {k for r in records for k in r} | {"kind"}
    names = {n for n in names if isinstance(n, str) and not _per_run(n) and n not in ROW_FIELDS}
    order = {name: i for i, name in enumerate((*CONFIG_FIELDS, *RECORD_FIELD_ORDER))}
    return sorted(names, key=lambda n: (order.get(n, len(order)), n))


def _shown_fields(records: Sequence[Mapping[str, Any]]) -> tuple[str, ...]:
    """Sampler, backbone, and every further field whose value differs among the records, null included: two
    records land in one configuration only when everything but the seed, the loss row and per-run outputs is
    equal, and each field that separates configurations is named in their labels."""
    extra = tuple(
        f
        for f in _candidate_fields(records)
        if f not in CONFIG_FIELDS[:2] and len({compared_value(r, f) for r in records}) > 1
    )
    return CONFIG_FIELDS[:2] + extra


def _text(value: Any) -> str:
    """A field's value as a configuration label shows it: ``?`` for null, ``64×128`` for a size."""
    if value is None:
        return "?"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, (list, tuple)) and value and all(isinstance(v, int) for v in value):
        return "×".join(str(v) for v in value)
    if isinstance(value, (list, tuple, dict)):
        return json.dumps(_plain_json(value), sort_keys=True, separators=(",", ":"), default=str)
    return str(value)


def config_key(r: Mapping[str, Any], shown: Sequence[str]) -> tuple:
    """The configuration a record belongs to: its values of the ``shown`` fields as labels (``sampler`` and
    ``backbone`` bare, ``?`` where unset; the others as ``name=value``)."""
    value = {f: run_kind(r) if f == "kind" else r.get(f) for f in shown}
    return tuple(
        ("?" if value[f] is None else str(value[f])) if f in CONFIG_FIELDS[:2] else f"{f}={_text(value[f])}"
        for f in shown
    )


def configs_of(records: Sequence[Mapping[str, Any]]) -> tuple[list[tuple], tuple[str, ...]]:
    """Distinct configurations (tuples over the shown fields), sorted, and the fields shown."""
    shown = _shown_fields(records)
    return sorted({config_key(r, shown) for r in records}), shown


def config_label(config: tuple) -> str:
    """How a configuration is named in tables, legends and captions: ``dense · resnet101 · kind=eval``."""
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
    #: (γ row, config) → the records aggregated there, one per seed (duplicates left out)
    members: dict[tuple, list[Mapping[str, Any]]] = field(default_factory=dict)
    #: Records left out as a repeat of one with the same configuration and seed: ``{path, reason, kind}``
    duplicates: list[dict[str, str]] = field(default_factory=list)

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


def _source(r: Mapping[str, Any]) -> str:
    return str(r.get("source") or r.get("run_dir") or "a record")


def _grouped(
    runs: Sequence[Mapping[str, Any]], shown: Sequence[str]
) -> tuple[dict[tuple, list[Mapping[str, Any]]], list[dict[str, str]]]:
    """Records by (row, configuration), one per seed: a repeat of a seed is left out, warned about and listed."""
    groups: dict[tuple, list[Mapping[str, Any]]] = {}
    seen: dict[tuple, Mapping[str, Any]] = {}
    duplicates: list[dict[str, str]] = []
    for r, row in zip(runs, _row_keys(runs)):
        point = (row, config_key(r, shown))
        seed = replicate_seed(r)
        first = seen.get((point, seed)) if seed is not None else None
        if first is not None:
            reason = (
                f"same configuration and seed {seed} as {_source(first)}: one result recorded twice (a rerun, "
                "or an eval of the same checkpoint), counted once"
            )
            warnings.warn(f"{_source(r)}: {reason}", ReportWarning, stacklevel=3)
            duplicates.append({"path": _source(r), "reason": reason, "kind": "duplicate"})
            continue
        if seed is not None:
            seen[(point, seed)] = r
        groups.setdefault(point, []).append(r)
    return groups, duplicates


def gamma_table(runs: Sequence[Mapping[str, Any]]) -> GammaTable:
    """Aggregate runs into Table II: rows γ (then ``loss=<name>``, ``?``), columns configuration × IoU range.

    Only records equal in everything but the seed share a cell (module docstring); a repeated seed counts once.
    """
    configs, shown = configs_of(runs)
    groups, duplicates = _grouped(runs, shown)
    table = GammaTable(
        configs=configs,
        config_labels={c: config_label(c) for c in configs},
        gammas=sorted({g for g, _ in groups}, key=_row_order),
        fields=shown,
        duplicates=duplicates,
    )
    for (g, c), members in groups.items():
        table.members[(g, c)] = members
        table.seeds[(g, c)] = [replicate_seed(m) for m in members]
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


def efficiency_table(
    runs: Sequence[Mapping[str, Any]], table: GammaTable | None = None
) -> list[dict[str, Any]]:
    """The paper's Table III: per configuration its parameters, best γ row by mean IoU_100, and efficiency score.

    ``table`` is ``gamma_table(runs)`` when already built. A configuration's records share ``params_m`` (it is a
    field that tells configurations apart); ``runs`` counts its records, a repeated seed once.
    """
    table = gamma_table(runs) if table is None else table
    out = []
    for c in table.configs:
        members = [m for (g, config), group in table.members.items() if config == c for m in group]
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

"""Full check of a dataset root: layout, frames per modality, timestamp counts, split, labels, md5 sums.

Unlike ``layout.check_layout`` (which stops at the first problem, for the dataset constructor), this
collects every problem it finds and a summary table, for ``python -m bev360.data verify``. The label check
reads every label file: each line must pass ``layout.LabelLimits`` (a failure is a problem naming the file and
line), and the objects are counted per class name, listing the names the class map does not know with their
counts (a note, not a failure: the reference ignores unknown classes too).
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bev360.data import layout
from bev360.data.errors import DatasetFormatError, DatasetLayoutError
from bev360.data.targets import ClassMap, check_class_map, describe_unknown, unknown_classes

__all__ = ["VerifyReport", "verify"]

_SHOW = 3  # example file names quoted per problem


@dataclass
class VerifyReport:
    """What ``verify`` found: one table row per modality, split and md5 summaries, and the problems."""

    root: Path
    version: str
    rows: list[tuple[str, str, str, str, str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    #: Objects per label class name over every readable label file, and those the class map does not list.
    class_counts: dict[str, int] = field(default_factory=dict)
    unknown_classes: dict[str, int] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """True when no problem was found."""
        return not self.problems

    def format(self) -> str:
        """Human-readable summary table, notes and problems."""
        head = ("modality", "frames", "timestamps", "dataformat", "missing")
        widths = [max(len(r[i]) for r in [head, *self.rows]) for i in range(len(head))]

        def line(r: tuple[str, ...]) -> str:
            return "  ".join(
                c.ljust(wd) if i == 0 else c.rjust(wd) for i, (c, wd) in enumerate(zip(r, widths))
            )

        out = [
            f"dataset {self.root} (version {self.version!r})",
            line(head),
            line(tuple("-" * w for w in widths)),
        ]
        out += [line(r) for r in self.rows]
        out += self.notes
        if self.problems:
            out.append(f"FAILED: {len(self.problems)} problem(s)")
            out += [f"  - {p}" for p in self.problems]
        else:
            out.append("OK")
        return "\n".join(out)


def _frame_names(folder: Path, modality: str, prefix: str | None) -> set[str]:
    ext = layout.EXTENSIONS[modality]
    n = layout.STEM_DIGITS + len(ext)
    return {
        name[: layout.STEM_DIGITS]
        for name in os.listdir(folder)
        if name.endswith(ext) and len(name) == n and (prefix is None or name.startswith(prefix))
    }


def _examples(items: list[str]) -> str:
    more = f" (+{len(items) - _SHOW} more)" if len(items) > _SHOW else ""
    return ", ".join(items[:_SHOW]) + more


def _check_modalities(tree: layout.Layout, report: VerifyReport, prefix: str | None) -> list[str]:
    """Table rows and per-modality problems; returns the image stems (sorted)."""
    image_dir = tree.data_dir("image")
    stems = sorted(_frame_names(image_dir, "image", prefix)) if image_dir.is_dir() else []
    if not image_dir.is_dir():
        report.problems.append(f"missing folder {image_dir} (every dataset needs image/data/*.png)")
    elif not stems:
        report.problems.append(f"no frames of version {report.version!r} in {image_dir}")
    counts: dict[str, int] = {}
    for modality in layout.MODALITIES:
        mdir, data = tree.modality_dir(modality), tree.data_dir(modality)
        optional = modality in ("ouster_points", "oxts")
        if not mdir.is_dir():
            if not optional:
                report.problems.append(f"missing folder {data}")
            report.rows.append((modality, "absent", "-", "-", "-"))
            continue
        names = _frame_names(data, modality, prefix) if data.is_dir() else set()
        if not data.is_dir():
            report.problems.append(f"missing folder {data}")
        ts_path = tree.timestamps_path(modality)
        if ts_path.is_file():
            counts[modality] = len(layout.read_timestamps(ts_path))
            ts = str(counts[modality])
        else:
            ts = "MISSING"
            report.problems.append(f"missing file {ts_path}")
        if modality == "image":
            fmt = "-"
        elif tree.dataformat_path(modality).is_file():
            fmt = "yes"
        else:
            fmt = "MISSING"
            report.problems.append(f"missing file {tree.dataformat_path(modality)}")
        missing = sorted(set(stems) - names)
        extra = sorted(names - set(stems))
        if missing and modality != "image":
            ext = layout.EXTENSIONS[modality]
            report.problems.append(
                f"{len(missing)} of {len(stems)} frames have no {modality} file: "
                f"{_examples([str(data / (s + ext)) for s in missing])}"
            )
        if extra:
            report.problems.append(
                f"{len(extra)} {modality} files have no image/data/<stem>.png: {_examples(sorted(extra))}"
            )
        report.rows.append((modality, str(len(names)), ts, fmt, str(len(missing))))
    if len(set(counts.values())) > 1:
        listing = ", ".join(f"{m}: {n}" for m, n in counts.items())
        report.problems.append(
            f"timestamps.txt line counts disagree ({listing}); every present modality needs one line per frame"
        )
    elif counts and image_dir.is_dir():
        # Timestamps cover every frame in the folder, whatever release the stems belong to
        # (docs/reference.md#timestamps-and-synchronisation, #quirk-length-counts-timestamp-lines).
        n_ts, n_all = next(iter(counts.values())), len(_frame_names(image_dir, "image", None))
        if n_ts != n_all:
            report.problems.append(
                f"timestamps.txt files list {n_ts} frames but {image_dir} holds {n_all} "
                "(the reference takes its length from image/timestamps.txt)"
            )
    return stems


def _check_split(tree: layout.Layout, report: VerifyReport, n_frames: int) -> None:
    path = tree.split_path(report.version)
    if not path.is_file():
        report.problems.append(f"missing split file {path}")
        return
    try:
        split = layout.read_split(path)
    except DatasetLayoutError as err:
        report.problems.append(str(err).splitlines()[0])
        return
    train, test = split["train_indices"], split["test_indices"]
    if test.size == 0:
        report.problems.append(f"{path}: test_indices (the held-out block) is empty")
        return
    contiguous = bool(np.array_equal(test, np.arange(test[0], test[-1] + 1)))
    block = f"{int(test[0])}..{int(test[-1])}" if contiguous else "NOT contiguous"
    union = np.union1d(train, test)
    covers = union.size == n_frames and (n_frames == 0 or (union[0] == 0 and union[-1] == n_frames - 1))
    report.notes.append(
        f"split {path.name}: train {train.size}, val {test.size} (block {block}), "
        f"{'covers' if covers else 'does NOT cover'} 0..{n_frames - 1}, no overlap"
    )
    if not contiguous:
        report.problems.append(
            f"{path}: test_indices is not one contiguous block (the real split is: docs/reference.md#split-pickle-and-sensor-metadata)"
        )
    if union.size and union[-1] >= n_frames:
        report.problems.append(f"{path}: index {int(union[-1])} is out of range for {n_frames} frames")
    elif not covers:
        missing = np.setdiff1d(np.arange(n_frames), union)
        report.problems.append(
            f"{path}: {missing.size} frame positions are in neither split, e.g. {missing[:_SHOW].tolist()}"
        )


def _check_labels(
    tree: layout.Layout,
    report: VerifyReport,
    stems: list[str],
    class_map: dict[str, str | None],
    limits: layout.LabelLimits,
) -> None:
    """Every label file through the line check; class names counted and the unknown ones listed."""
    counts: Counter[str] = Counter()
    bad: list[str] = []
    # A missing label file is reported by the modality check already.
    files = [tree.label_path(s) for s in stems if tree.label_path(s).is_file()]
    for path in files:
        try:
            counts.update(obj.cls for obj in layout.read_labels(path, limits))
        except DatasetFormatError as err:
            bad.append(str(err))
    report.problems += bad[:_SHOW]
    if len(bad) > _SHOW:
        report.problems.append(f"... and {len(bad) - _SHOW} more label files fail the label check")
    report.class_counts = dict(sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))
    report.unknown_classes = unknown_classes(counts, class_map)
    listing = ", ".join(
        f"{name} {n} → " + ((class_map[name] or "ignored") if name in class_map else "not mapped")
        for name, n in report.class_counts.items()
    )
    report.notes.append(
        f"labels: {sum(counts.values())} objects in {len(files) - len(bad)} readable files"
        + (f": {listing}" if listing else "")
    )
    if report.unknown_classes:
        report.notes.append(
            f"labels: {sum(report.unknown_classes.values())} objects have a class the class map does not list "
            f"(ignored by training): {describe_unknown(report.unknown_classes, class_map)}; map them in "
            "data.class_map (or --class-map NAME=GROUP here)"
        )


def _check_md5(tree: layout.Layout, report: VerifyReport) -> None:
    path = tree.md5_path()
    if not path.is_file():
        report.notes.append(f"md5: {path.name} absent, checksums skipped")
        return
    try:
        listed = layout.read_md5sums(path)
        bad = layout.check_md5sums(tree.root)
    except DatasetLayoutError as err:
        report.problems.append(str(err).splitlines()[0])
        return
    if bad:
        report.problems.append(
            f"{len(bad)} of {len(listed)} files in {path.name} are missing or changed: {_examples(bad)}"
        )
    else:
        report.notes.append(f"md5: {len(listed)} files checked, all match")


def verify(
    root: str | Path,
    version: str = "initial",
    check_md5: bool = True,
    class_map: ClassMap | None = None,
    label_limits: layout.LabelLimits | Mapping[str, float] | None = None,
) -> VerifyReport:
    """Check a dataset root completely and return a report (``report.ok``, ``report.format()``).

    ``class_map`` and ``label_limits`` are those of the config (``data.class_map``, ``data.label_limits``;
    default the built-in ones).
    """
    names = check_class_map(class_map)
    limits = layout.LabelLimits.of(label_limits)
    tree = layout.Layout(Path(root))
    report = VerifyReport(tree.root, version)
    prefix = layout.version_prefix(version)
    if not tree.root.is_dir():
        report.problems.append(f"dataset root {tree.root} does not exist or is not a folder")
        return report
    stems = _check_modalities(tree, report, prefix)
    if stems:
        _check_split(tree, report, len(stems))
    if stems and tree.data_dir("labels").is_dir():
        _check_labels(tree, report, stems, names, limits)
    if tree.data_dir("ouster_points").is_dir():
        try:
            layout.read_os1(tree.os1_path())
        except DatasetLayoutError as err:
            report.problems.append(str(err).splitlines()[0])
    if check_md5:
        _check_md5(tree, report)
    if not report.problems:  # the dataset constructor's own check must agree with ours
        try:
            layout.check_layout(tree.root, version, require_lidar=tree.data_dir("ouster_points").is_dir())
        except DatasetLayoutError as err:
            report.problems.append(f"layout check: {err.problem}")
    return report

"""The run record: the ``metrics.json`` schema, its atomic write, its validated read and the efficiency score.

``bev360.train`` and ``bev360.eval`` write one record per run; the sweep, the report, the W&B summary and the
dashboard notebook read it through this module and nowhere else. It needs only the standard library, so
reading results never loads torch, Lightning or Hydra.

Schema versions:

- **2**, the current one: version 1 plus what makes two runs comparable and tells an evaluation from a
  training run: ``kind`` (``train`` or ``eval``), ``data_fingerprint`` (the data set's split file and
  frame count, ``bev360.data.Dur360BEVDataModule.data_fingerprint``) beside ``data_root`` (now the
  resolved absolute folder, for training runs too) and ``evaluated_ckpt`` (eval: the checkpoint it
  evaluated). Train and eval also fill ``image_size`` with the size the network saw (the camera's when
  ``data.image_size`` is null).
- **1**: the version-2 fields less those three; ``"schema_version": 1`` first in the file.
  ``split_frames`` and ``val_source`` were added within version 1, so older version-1 files read with
  ``split_frames`` empty and ``val_source`` null (those runs validated on the held-out test block).
- **0**: files written before the version key existed, with the fields of version 1. They read as
  version 0 (``read_record(path, legacy=False)`` refuses them instead).

Version 0 and 1 files read unchanged under version 2: a field they lack is null (``split_frames``
empty), and nothing is filled in (a version-1 eval record has ``kind`` null; :func:`run_kind` tells it
apart by its ``train_seed``). Writing always stamps the current version, so an older record written
back becomes version 2. A reader refuses versions newer than :data:`SCHEMA_VERSION`: a later bev360 may
have changed what a field means. Keys the schema does not know are kept in :attr:`RunRecord.extra`,
checked only for their text and depth, and written back as they were.

Every malformed file, whatever is wrong with it (not JSON, nested too deep, text that is not Unicode, a
wrong type), raises :class:`RecordError` naming the file and the field, and nothing else.
"""

from __future__ import annotations

import json
import math
import numbers
import os
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from bev360.errors import UserError

#: The file name of a run record in its run folder.
METRICS_FILE = "metrics.json"
#: The version this module writes, and the newest it reads.
SCHEMA_VERSION = 2
#: The version given to records without ``schema_version`` (written before the key existed).
LEGACY_VERSION = 0
#: Where the headline figures of a record come from.
STAGES = ("val", "test")
#: What a record is the result of (``kind``): a training run, or an evaluation of a checkpoint.
KINDS = ("train", "eval")
#: The splits whose frames a record counts (``split_frames``).
SPLITS = ("train", "val", "test")
#: IoU fields, by the side of the square around the car in metres.
IOU_FIELDS = ("iou_100", "iou_50", "iou_20")
#: The numbers that score a run (the sweep stores them as each trial's user attributes).
SCORE_FIELDS = (*IOU_FIELDS, "eff_score", "params_m")
#: The fields a dashboard sorts and compares runs by (the W&B summary gets them as ``final/<field>``).
HEADLINE_FIELDS = (*SCORE_FIELDS, "stage", "sampler", "backbone", "loss", "gamma", "seed", "steps")
#: Config keys, as a sweep names its parameters (Hydra override keys), that set a record field one to one.
PARAM_FIELDS: Mapping[str, str] = {
    "model.loss.gamma": "gamma",
    "seed": "seed",
    "sampler": "sampler",
    "backbone": "backbone",
    "experiment": "experiment",
}


#: How deep lists and objects may nest in the keys the schema does not define (its own fields nest twice at most).
MAX_EXTRA_DEPTH = 32


class RecordError(UserError, ValueError):
    """A run record that cannot be read or written; the message names the file, the field and the fix."""

    def __init__(self, reason: str, path: str | os.PathLike[str] | None = None) -> None:
        self.reason = reason
        self.path = None if path is None else str(path)
        super().__init__(reason if self.path is None else f"{self.path}: {reason}")


class RecordNotFoundError(RecordError, FileNotFoundError):
    """No record at the given path (also a FileNotFoundError, for callers that catch that)."""


def eff_score(iou_100: float, params_m: float) -> float:
    """Efficiency score 100·IoU₁₀₀ / parameters in millions (paper Table II scale: 0.326 at 8.40 M → 3.88)."""
    # float() first: callers pass logged tensors as well as numbers.
    iou_100, params_m = float(iou_100), float(params_m)
    if not (0.0 <= iou_100 <= 1.0):
        raise ValueError(f"eff_score: iou_100 must be a fraction in [0, 1] (not a percentage), got {iou_100}")
    if not (math.isfinite(params_m) and params_m > 0):
        raise ValueError(
            f"eff_score: params_m must be a positive parameter count in millions, got {params_m}"
        )
    return 100.0 * iou_100 / params_m


def _kind(kind: str, default: Any = None) -> Any:
    """A dataclass field whose value is checked and normalised as ``kind`` (see ``_checked``)."""
    if isinstance(default, (dict, list)):
        return field(default_factory=lambda: type(default)(default), metadata={"kind": kind})
    return field(default=default, metadata={"kind": kind})


@dataclass(kw_only=True)
class RunRecord:
    """One run's ``metrics.json``: headline IoUs, efficiency, the parts of the model, provenance and paths.

    Every field but ``schema_version`` may be null (None): a run that neither validated nor tested has no IoUs,
    eval has no validation stage. Constructing a record checks every field and normalises numbers (an
    integral float seed becomes an int, an int γ a float) and paths (``os.PathLike`` becomes ``str``).
    """

    schema_version: int = SCHEMA_VERSION
    # What ran.
    task_name: str | None = _kind("str")
    experiment: str | None = _kind("str")  # the experiment= option, if any
    kind: str | None = _kind("run_kind")  # "train" or "eval" (version 2; null in older records)
    stage: str | None = _kind("stage")  # "val" or "test": where the headline figures below come from
    # Headline figures: IoUs as fractions, parameters in millions, 100·IoU_100 / params_m.
    iou_100: float | None = _kind("fraction")
    iou_50: float | None = _kind("fraction")
    iou_20: float | None = _kind("fraction")
    params_m: float | None = _kind("positive")
    eff_score: float | None = _kind("nonneg")
    # Every logged metric of each stage, without its "val/" or "test/" prefix (empty when the stage did not run).
    val: dict[str, float] = _kind("metrics", {})
    test: dict[str, float] = _kind("metrics", {})
    # The data's splits: frames per split ({"train": n, "val": n, "test": n}) and where validation came from
    # (data.val_source: "train_holdout" or "test_block", docs/validation.md); empty / null in older records.
    split_frames: dict[str, int] = _kind("splits", {})
    val_source: str | None = _kind("str")
    # The model.
    sampler: str | None = _kind("str")
    backbone: str | None = _kind("str")
    loss: str | None = _kind("str")  # the segmentation loss by name: "focal", "bce", ...
    gamma: float | None = _kind("nonneg")  # focal-loss γ
    compat: str | None = _kind("str")
    neck: str | None = _kind("str")
    # How it ran: eval's `seed` seeds the evaluation, `train_seed` is the checkpoint's training seed.
    seed: int | None = _kind("int")
    train_seed: int | None = _kind("int")
    steps: int | None = _kind("count")
    epochs: int | None = _kind("count")
    precision: str | None = _kind("str")
    image_size: list[int] | None = _kind("size")  # [height, width] of the input frames
    batch_size: int | None = _kind("count")
    data_root: str | None = _kind("str")  # the data set's folder (absolute from version 2; train too)
    data_fingerprint: str | None = _kind("str")  # sha256 of the split file and the frame count (version 2)
    wall_time_s: float | None = _kind("nonneg")
    git_rev: str | None = _kind("str")
    # Where things are: the run folder (output_dir and run_dir name the same one), checkpoints, files written.
    output_dir: str | None = _kind("str")
    run_dir: str | None = _kind("str")
    ckpt_path: str | None = _kind("str")  # the checkpoint the headline figures came from
    checkpoint: str | None = _kind("str")  # train: last.ckpt; eval: the checkpoint evaluated
    evaluated_ckpt: str | None = _kind("str")  # eval: the checkpoint evaluated (version 2); train: null
    best_checkpoint: str | None = _kind("str")
    metrics_json: str | None = _kind("str")
    bev_picture: str | None = _kind("str")
    #: Keys the schema does not define, kept as read (unchecked) and written back at the top level.
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        """Check every field; raise RecordError naming the first bad one."""
        self._check()

    def _check(self) -> None:
        if not isinstance(self.extra, dict) or not all(isinstance(k, str) for k in self.extra):
            raise RecordError(f"`extra` must map names to values, got {_shown(self.extra)}")
        # Text and depth first: the messages below quote values, which must be printable and finite to quote.
        for name, value in [
            (f.name, getattr(self, f.name)) for f in fields(self) if f.name != "extra"
        ] + list(self.extra.items()):
            problem = _structure_problem(value)
            if problem is None and not _is_text(name):
                problem = "has a name that is not valid Unicode text (an unpaired surrogate)"
            if problem is not None:
                raise RecordError(
                    f"`{_printable(name)}` {problem}; this file was not written by bev360 as it is: "
                    "rerun the run or delete the file"
                )
        version = self.schema_version
        if isinstance(version, bool) or not isinstance(version, int):
            raise RecordError(
                f"`schema_version` must be an integer, got {_shown(version)}; this is not a bev360 run record"
            )
        if version > SCHEMA_VERSION:
            raise RecordError(
                f"schema version {version} is newer than this bev360 reads (≤ {SCHEMA_VERSION}); "
                "upgrade bev360 to read it"
            )
        if version < LEGACY_VERSION:
            raise RecordError(
                f"`schema_version` {version} does not exist; versions are 0 to {SCHEMA_VERSION}"
            )
        for f in fields(self):
            kind = f.metadata.get("kind")
            if kind is not None:
                setattr(self, f.name, _checked(f.name, kind, getattr(self, f.name)))
        clash = sorted(set(self.extra) & _FIELD_NAMES)
        if clash:
            raise RecordError(f"`extra` holds schema fields {clash}; set them as fields of the record")

    @classmethod
    def from_dict(
        cls, data: Any, *, source: str | os.PathLike[str] | None = None, legacy: bool = True
    ) -> RunRecord:
        """A checked record from a decoded ``metrics.json`` (or any mapping of its fields); unknown keys → extra.

        ``source`` names the file in errors. Without ``schema_version`` the mapping reads as version 0, or, when
        ``legacy`` is False, is refused.
        """
        if not isinstance(data, Mapping):
            raise RecordError(
                f"expected a JSON object of run fields, got a JSON {_json_type(data)}; this is not a bev360 "
                f"run record ({METRICS_FILE} is written by `python -m bev360.train` / `bev360.eval`)",
                source,
            )
        values = dict(data)
        if "schema_version" not in values:
            if not legacy:
                raise RecordError(
                    "no `schema_version`: written before records were versioned; read it with legacy=True "
                    "or write it again with bev360.record.write_record",
                    source,
                )
            values["schema_version"] = LEGACY_VERSION
        elif values["schema_version"] is None:
            raise RecordError(
                f"`schema_version` is null; set it to {SCHEMA_VERSION} or remove the key (version 0)", source
            )
        known = {k: v for k, v in values.items() if k in _FIELD_NAMES}
        extra = {str(k): v for k, v in values.items() if k not in _FIELD_NAMES}
        try:
            return cls(**known, extra=extra)
        except RecordError as err:
            raise RecordError(err.reason, source) from None

    def to_dict(self) -> dict[str, Any]:
        """The record as JSON-ready plain values, in schema order, ``extra`` keys last."""
        out: dict[str, Any] = {}
        for f in fields(self):
            if f.name == "extra":
                continue
            value = getattr(self, f.name)
            out[f.name] = (
                dict(value) if isinstance(value, dict) else list(value) if isinstance(value, list) else value
            )
        out.update(self.extra)
        return out

    def headline(self, names: Sequence[str] = HEADLINE_FIELDS) -> dict[str, Any]:
        """The named fields that are set (not None): by default the headline figures and what produced them."""
        unknown = [n for n in names if n not in _FIELD_NAMES]
        if unknown:
            raise KeyError(f"not fields of a run record: {unknown}")
        return {n: getattr(self, n) for n in names if getattr(self, n) is not None}


_FIELD_NAMES = frozenset(f.name for f in fields(RunRecord)) - {"extra"}


def run_kind(data: Mapping[str, Any]) -> str:
    """What a record (a RunRecord's ``to_dict()`` or a report record) is the result of: ``train`` or ``eval``.

    ``kind`` where it is set; a record from before the field (version 0 or 1) is an eval when it names the seed
    that trained its checkpoint (``train_seed``, which only eval writes) or its task is ``eval``, else training.
    """
    kind = data.get("kind")
    if kind in KINDS:
        return str(kind)
    return "eval" if data.get("train_seed") is not None or data.get("task_name") == "eval" else "train"


def _is_text(text: str) -> bool:
    """Whether ``text`` is valid Unicode (no unpaired surrogate), i.e. can be written as UTF-8 (HTML, JSON)."""
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def _printable(text: str) -> str:
    """``text`` with unpaired surrogates escaped (``\\ud800``), so a message about it can be printed and written."""
    text = text.encode("utf-8", "backslashreplace").decode("utf-8")
    # Line breaks and other control characters escaped too (``\\n``): an error message stays on one line.
    return "".join(ch if ch.isprintable() else repr(ch)[1:-1] for ch in text)


def _shown(value: Any, limit: int = 80) -> str:
    """``repr(value)``, cut to ``limit`` characters: a message quotes a wrong value, not a megabyte of it."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _structure_problem(value: Any, max_depth: int = MAX_EXTRA_DEPTH) -> str | None:
    """What makes a decoded JSON value unfit for a record (too deep, text that is not Unicode), or None.

    Walked with an explicit stack, not recursion: the point is to refuse nesting before anything recurses into it.
    """
    stack: list[tuple[Any, int]] = [(value, 0)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, str):
            if not _is_text(item):
                quoted = _printable(item)[:60]
                return f'holds text that is not valid Unicode (an unpaired surrogate in "{quoted}")'
            continue
        if isinstance(item, (dict, list, tuple)):
            if depth >= max_depth:
                return f"nests lists or objects deeper than {max_depth} levels"
            if isinstance(item, dict):
                stack.extend((k, depth + 1) for k in item)
                stack.extend((v, depth + 1) for v in item.values())
            else:
                stack.extend((v, depth + 1) for v in item)
    return None


def _json_type(value: Any) -> str:
    """How JSON calls the type of a decoded value (arrays as ``list``, the word most readers know)."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, (int, float)):
        return "number"
    if isinstance(value, str):
        return "string"
    return "list" if isinstance(value, list) else type(value).__name__


def _number(name: str, value: Any, nullable: bool = True) -> float:
    number = math.nan
    if isinstance(value, numbers.Real) and not isinstance(value, bool):
        try:
            number = float(value)
        except OverflowError:  # an integer beyond any float (JSON allows 400 digits)
            pass
    if not math.isfinite(number):
        raise RecordError(
            f"`{name}` must be a finite number{' or null' if nullable else ''}, got {_shown(value)} "
            f"({_json_type(value)}); write it as a JSON number"
        )
    return number


def _integer(name: str, value: Any) -> int:
    if isinstance(value, float) and value.is_integer():
        value = int(value)  # JSON writers may print an integral float (3.0)
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise RecordError(f"`{name}` must be an integer or null, got {_shown(value)} ({_json_type(value)})")
    return int(value)


def _checked(name: str, kind: str, value: Any) -> Any:
    """``value`` of field ``name`` checked as ``kind`` and normalised; None passes (but not for mappings)."""
    if kind == "splits":
        if value is None:
            return {}
        if not isinstance(value, Mapping):
            raise RecordError(
                f"`{name}` must be an object of split name → frame count, got {_json_type(value)}"
            )
        unknown = sorted(str(k) for k in value if k not in SPLITS)
        if unknown:
            raise RecordError(f"`{name}` names splits {unknown}; the splits are {', '.join(SPLITS)}")
        counts = {str(k): _integer(f"{name}.{k}", v) for k, v in value.items()}
        negative = sorted(k for k, v in counts.items() if v < 0)
        if negative:
            raise RecordError(f"`{name}.{negative[0]}` must be a frame count ≥ 0, got {counts[negative[0]]}")
        return counts
    if kind == "metrics":
        if value is None:
            return {}
        if not isinstance(value, Mapping):
            raise RecordError(f"`{name}` must be an object of metric name → number, got {_json_type(value)}")
        return {str(k): _number(f"{name}.{k}", v, nullable=False) for k, v in value.items()}
    if value is None:
        return None
    if kind in ("str", "stage", "run_kind"):
        if isinstance(value, os.PathLike):
            value = os.fspath(value)
        if not isinstance(value, str):
            raise RecordError(f"`{name}` must be a string or null, got {_shown(value)} ({_json_type(value)})")
        if kind == "stage" and value not in STAGES:
            raise RecordError(f"`{name}` must be one of {', '.join(STAGES)} or null, got {_shown(value)}")
        if kind == "run_kind" and value not in KINDS:
            raise RecordError(f"`{name}` must be one of {', '.join(KINDS)} or null, got {_shown(value)}")
        return value
    if kind in ("int", "count"):
        out = _integer(name, value)
        if kind == "count" and out < 0:
            raise RecordError(f"`{name}` must be ≥ 0, got {out}")
        return out
    if kind == "size":
        if (
            isinstance(value, (str, bytes))
            or not isinstance(value, Sequence)
            or len(value) != 2
            or any(isinstance(v, bool) or not isinstance(v, numbers.Integral) or v <= 0 for v in value)
        ):
            raise RecordError(
                f"`{name}` must be [height, width] in positive integers or null, got {_shown(value)}"
            )
        return [int(v) for v in value]
    number = _number(name, value)
    if kind == "fraction" and not 0.0 <= number <= 1.0:
        raise RecordError(
            f"`{name}` = {number!r} is outside [0, 1]; write IoU as a fraction, not a percentage"
        )
    if kind == "positive" and number <= 0:
        raise RecordError(f"`{name}` must be the positive parameter count in millions, got {number!r}")
    if kind == "nonneg" and number < 0:
        raise RecordError(f"`{name}` must be ≥ 0, got {number!r}")
    return number


def read_record(path: str | os.PathLike[str], *, legacy: bool = True) -> RunRecord:
    """The checked record in ``path`` (a ``metrics.json``); RecordError names the file and what to do.

    Files without ``schema_version`` read as version 0 unless ``legacy`` is False.
    """
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise RecordNotFoundError(
            f"no such file; `python -m bev360.train` and `bev360.eval` write {METRICS_FILE} in each run's "
            "output dir: pass that folder's file (did the run finish?)",
            path,
        ) from None
    except UnicodeDecodeError as err:
        raise RecordError(
            f"not UTF-8 text (byte {err.start}); this is not a run record: delete it or rerun the run", path
        ) from None
    except OSError as err:
        raise RecordError(
            f"cannot read the file ({err.strerror or err}); check it is a readable file", path
        ) from err
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise RecordError(
            f"malformed JSON at line {err.lineno} column {err.colno}: {err.msg}; the file is cut short or was "
            "edited by hand: rerun the run or delete the file",
            path,
        ) from None
    except ValueError as err:  # not a JSONDecodeError: an integer longer than Python converts (4300 digits)
        raise RecordError(
            f"cannot be decoded ({_shown(str(err))}); this is not a run record: delete it or rerun the run",
            path,
        ) from None
    except RecursionError:
        raise RecordError(
            f"lists or objects nested too deep to decode (a record nests {MAX_EXTRA_DEPTH} levels at most); "
            "this is not a run record: delete it or rerun the run",
            path,
        ) from None
    return RunRecord.from_dict(data, source=path, legacy=legacy)


def write_record(path: str | os.PathLike[str], record: RunRecord) -> Path:
    """Write ``record`` to ``path`` as indented JSON at the current schema version, atomically; returns the path.

    The text goes to a temporary file in the same folder, which then replaces ``path`` in one step: a reader
    (report, sweep) sees the old record or the new one, never half of one. If writing fails (a full disk), the
    temporary file is removed and ``path`` is left as it was.
    """
    if not isinstance(record, RunRecord):
        raise TypeError(f"write_record needs a RunRecord, got {type(record).__name__}; build one first")
    path = Path(path)
    data = record.to_dict()
    data["schema_version"] = SCHEMA_VERSION
    # Fields may have been assigned since the record was built: check again before touching the file.
    RunRecord.from_dict(data, source=path)
    try:
        payload = (json.dumps(data, indent=2, allow_nan=False, default=str) + "\n").encode("utf-8")
    except ValueError as err:  # a NaN among the unchecked extra keys: strict JSON has no NaN
        raise RecordError(
            f"cannot be written as JSON ({err}); drop the non-finite extra value", path
        ) from None
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    # O_EXCL: never write into someone else's file; mode 0o666 less the umask, like any new file.
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        try:
            view = memoryview(payload)
            while view:
                view = view[os.write(fd, view) :]
            os.fsync(fd)  # the bytes are on disk before the name points at them
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path

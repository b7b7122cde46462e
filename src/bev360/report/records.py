"""Collecting the report's inputs: finished runs (``metrics.json``, read through ``bev360.record``) and the
COMPLETE trials of Optuna studies, as plain dicts with the record's fields plus where each came from."""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from bev360.errors import UserError
from bev360.record import IOU_FIELDS, METRICS_FILE, PARAM_FIELDS, RecordError, RunRecord, read_record

# The efficiency score of the run record, under the name the report has always offered.
from bev360.record import eff_score as efficiency

#: IoU keys of metrics.json, by square side length in metres (docs/reference.md).
IOU_KEYS = IOU_FIELDS


class ReportWarning(UserWarning):
    """A metrics file, trial or picture the report skipped or corrected."""


class RunsPathError(UserError, FileNotFoundError):
    """A runs folder or metrics file given to the report that does not exist."""


def printable(text: str) -> str:
    """``text`` fit to print and to write as UTF-8: unpaired surrogates (a file name that is not UTF-8, a crafted
    record) escaped as ``\\udcff``, so naming a bad file never fails itself."""
    return text.encode("utf-8", "backslashreplace").decode("utf-8")


def note(issues: list[dict] | None, path: str, reason: str, kind: str = "skipped") -> None:
    """Warn about ``path`` and, when ``issues`` is given, list it there as ``{path, reason, kind}``."""
    path, reason = printable(str(path)), printable(str(reason))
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
        note(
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
    found = next((c for c in candidates if _is_file(c)), None)
    record["bev_picture"] = str(found.resolve()) if found else None
    record["bev_picture_missing"] = None if found else str(pic)


def _is_file(path: Path) -> bool:
    """Whether ``path`` is a file; False for a name the system refuses (too long, a NUL byte in it)."""
    try:
        return path.is_file()
    except (OSError, ValueError):
        return False


def read_metrics(path: str | Path, issues: list[dict] | None = None) -> dict[str, Any] | None:
    """One run's metrics.json as a validated record, or None (with a ReportWarning and an entry in ``issues``)."""
    path = Path(path)
    if printable(str(path)) != str(path):
        # A file name that is not UTF-8 could not be written into the page: the file is named, escaped, instead.
        note(issues, str(path), "the file name is not UTF-8 text; rename its folder to read it")
        return None
    try:
        record = _finished(read_record(path), str(path))
    except RecordError as err:
        note(issues, str(path), err.reason)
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
            raise RunsPathError(
                f"runs path {printable(str(p))} does not exist; pass the folder that holds the runs (default "
                "`logs/`, where `python -m bev360.train` writes) or a metrics.json file"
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


def storage_url(storage: str | Path) -> str:
    """An existing Optuna storage as a URL (SQLAlchemy or ``journal:<file>``); a plain path means SQLite.

    Missing files raise FileNotFoundError: opening one would create an empty study database, and the report
    only reads.
    """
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
                f"Optuna storage {path} does not exist; run the study first "
                "(`python -m bev360.train hparams_search=...`)"
            )
        return f"sqlite:///{path.resolve()}"
    if text.startswith("sqlite:///") and text != "sqlite:///:memory:":
        path = Path(text.removeprefix("sqlite:///"))
        if not path.is_file():
            raise FileNotFoundError(
                f"Optuna storage {text}: no database file at {path}; check --storage or run the study first"
            )
    return text


def redact(url: str) -> str:
    """A storage URL fit to print: any password replaced by *** (``bev360.study.display_url``)."""
    from bev360.study.storage import display_url

    return display_url(url)


#: Attributes of a trial run over several seeds (``hydra.sweeper.seeds``) that describe the trial as a whole: its
#: means over the seeds, their spread and the trial's folder. Each seed's record takes its own values instead.
SEEDED_TRIAL_ATTRS = frozenset(
    {"seed_results", "run_dir", "iou_100", "iou_50", "iou_20", "eff_score", "params_m"}
)


def _trial_records(trial: Any, study: str, url: str, issues: list[dict] | None) -> list[dict[str, Any]]:
    """One record per COMPLETE trial, or, for a trial run over several seeds, one per seed (its ``seed_results``),
    so the tables aggregate seeds of a study's trial as they aggregate the seeds of a grid."""
    results = trial.user_attrs.get("seed_results")
    if results is None:
        record = _trial_record(trial, study, url, issues, dict(trial.user_attrs), trial.value)
        return [] if record is None else [record]
    where = f"optuna:{study}/trial {trial.number}"
    if not isinstance(results, list) or not all(isinstance(r, Mapping) for r in results):
        note(issues, where, "seed_results is not a list of per-seed results; the sweeper writes one per seed")
        return []
    shared = {
        k: v for k, v in trial.user_attrs.items() if k not in SEEDED_TRIAL_ATTRS and not k.endswith("_std")
    }
    records = []
    for result in results:
        attrs = {**shared, **{k: v for k, v in result.items() if k != "value"}}
        record = _trial_record(
            trial, study, url, issues, attrs, result.get("value"), f"{where} seed {result.get('seed')}"
        )
        if record is not None:
            record["trial_value"] = trial.value  # the mean over the seeds, as Optuna holds it
            records.append(record)
    return records


def _trial_record(
    trial: Any,
    study: str,
    url: str,
    issues: list[dict] | None,
    attrs: Mapping[str, Any],
    value: Any,
    where: str | None = None,
) -> dict[str, Any] | None:
    where = where or f"optuna:{study}/trial {trial.number}"
    raw: dict[str, Any] = {}
    run_dir = attrs.get("run_dir")
    if isinstance(run_dir, str) and _is_file(Path(run_dir) / METRICS_FILE):
        # The run's own record fills in what the trial did not store (sampler, backbone, picture, …). A bad one
        # is passed over: the trial's attributes stand alone, and collect_runs lists the file when it scans it.
        try:
            raw.update(read_record(Path(run_dir) / METRICS_FILE).to_dict())
        except RecordError:
            pass
    for name, param in trial.params.items():
        # Only parameters whose config key sets a record field ("model.loss.gamma" → gamma), by exact name.
        if name in PARAM_FIELDS:
            raw[PARAM_FIELDS[name]] = param
    raw.update(attrs)
    try:
        record = _finished(RunRecord.from_dict(raw, source=where), where)
    except RecordError as err:
        note(issues, where, err.reason)
        return None
    record.update(
        origin="trial", source=where, study=study, storage=redact(url), trial=trial.number, value=value
    )
    _check_eff_score(record, where, issues)
    _resolve_picture(record, Path(run_dir) if isinstance(run_dir, str) else None)
    return record


def collect_studies(
    storage: str | Path,
    study_name: str | None = None,
    issues: list[dict] | None = None,
    *,
    timeout: float | None = None,
) -> tuple[list[dict], list[dict]]:
    """COMPLETE trials of one study (or every study in ``storage``) as records, and one summary per study.

    A trial run over several seeds gives one record per seed (``seed`` set, ``value`` that seed's objective,
    ``trial_value`` the trial's mean); the summary's ``reported`` counts trials.

    A storage that cannot be read (corrupt, locked for longer than ``timeout`` s, unreachable) raises
    ``bev360.study.StorageError``, which names it.
    """
    from bev360.study import storage_errors

    url = storage_url(storage)
    with storage_errors(url):
        return _collect_studies(url, study_name, issues, timeout)


def _collect_studies(
    url: str, study_name: str | None, issues: list[dict] | None, timeout: float | None
) -> tuple[list[dict], list[dict]]:
    import optuna

    from bev360.study import open_storage
    from bev360.study.storage import DEFAULT_TIMEOUT_S

    opened = open_storage(url, timeout=DEFAULT_TIMEOUT_S if timeout is None else timeout)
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
            records
            for t in frozen
            if t.state == optuna.trial.TrialState.COMPLETE
            and (records := _trial_records(t, name, url, issues))
        ]
        trials.extend(r for records in kept for r in records)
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

"""``python -m bev360.report [RUNS_DIR ...] [--study NAME] [--storage URL] [--out FILE]``: write the report page."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import bev360.report
from bev360.report.page import DEFAULT_TITLE, count_trials, render_html
from bev360.report.records import collect_runs, collect_studies

DEFAULT_RUNS_DIR = "logs"


def _default_storage(study: str) -> str:
    """Where a study lives when no --storage is given: the sweeper's default, ``logs/optuna/<study>.db``."""
    from bev360.study.storage import default_storage

    return default_storage(DEFAULT_RUNS_DIR, study)


def study_sources(studies: Sequence[str], storages: Sequence[str]) -> list[tuple[str, str | None]]:
    """Pair --study and --storage options into (storage, study name or None for all studies)."""
    from bev360.study.storage import resolve_url

    storages = [resolve_url(s, "--storage") for s in storages]
    if not storages:
        return [(_default_storage(name), name) for name in studies]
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


def parser() -> argparse.ArgumentParser:
    """The command line's options."""
    description = (bev360.report.__doc__ or "").split("\n\n")[0]
    p = argparse.ArgumentParser(prog="python -m bev360.report", description=description)
    p.add_argument(
        "runs_dirs",
        nargs="*",
        metavar="RUNS_DIR",
        help=f"folders searched for metrics.json (default {DEFAULT_RUNS_DIR}/)",
    )
    p.add_argument("--study", action="append", default=[], help="Optuna study name (repeatable)")
    p.add_argument(
        "--storage",
        action="append",
        default=[],
        help=(
            f"Optuna storage URL or SQLite file (repeatable; default {DEFAULT_RUNS_DIR}/optuna/<study>.db); a "
            "password as '${oc.env:BEV360_STORAGE_PASSWORD}', read from the environment, not the command line"
        ),
    )
    p.add_argument(
        "--storage-timeout",
        type=float,
        default=None,
        metavar="S",
        help="seconds to wait for a SQLite study another process holds locked (default 60)",
    )
    p.add_argument("--out", default="reports/index.html", help="HTML file to write (default %(default)s)")
    p.add_argument("--top-k", type=int, default=10, help="best runs listed (default %(default)s)")
    p.add_argument("--title", default=DEFAULT_TITLE)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: collect runs and trials, write the HTML report, print where it went."""
    from bev360.study.storage import StorageError  # imports optuna, so not at module level

    cli = parser()
    args = cli.parse_args(argv)
    issues: list[dict] = []
    runs_dirs = args.runs_dirs
    if not runs_dirs:
        if not Path(DEFAULT_RUNS_DIR).is_dir() and (args.study or args.storage):
            runs_dirs = []  # only the study was asked for
        else:
            runs_dirs = [DEFAULT_RUNS_DIR]
    try:
        sources = study_sources(args.study, args.storage)
        runs = collect_runs(runs_dirs, issues) if runs_dirs else []
        trials: list[dict] = []
        studies: list[dict] = []
        for storage, name in sources:
            t, s = collect_studies(storage, name, issues, timeout=args.storage_timeout)
            trials += t
            studies += s
    except (FileNotFoundError, KeyError, ValueError, StorageError) as err:
        cli.error(str(err.args[0]) if isinstance(err, KeyError) else str(err))
    path = render_html(
        runs, trials, args.out, studies=studies, issues=issues, top_k=args.top_k, title=args.title
    )
    skipped = sum(1 for i in issues if i["kind"] == "skipped")
    print(f"report: {path} ({len(runs)} runs, {count_trials(trials)} trials, {skipped} skipped files)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

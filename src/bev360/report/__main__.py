"""``python -m bev360.report [RUNS_DIR ...] [--study NAME] [--storage URL] [--out FILE]``: write the report page.

Bad input (a runs folder that does not exist, no readable record at all, a storage that cannot be read) is one
``error: ...`` line on stderr and exit status 2; each skipped file is one ``warning: <file>: <why>`` line.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, NoReturn

import bev360.report
from bev360.errors import USER_ERROR_EXIT, UserError
from bev360.report.page import DEFAULT_TITLE, count_trials, render_html
from bev360.report.records import ReportWarning, collect_runs, collect_studies, printable, redact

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


def _fail(message: str) -> NoReturn:
    """End the command on bad input: one ``error:`` line, exit status 2."""
    print(f"error: {printable(message)}", file=sys.stderr, flush=True)
    raise SystemExit(USER_ERROR_EXIT)


@contextmanager
def _one_line_warnings() -> Iterator[None]:
    """Print each ReportWarning once as ``warning: <message>`` (no source line); other warnings as usual."""
    shown: set[str] = set()
    with warnings.catch_warnings():
        default = warnings.showwarning

        def show(message: Any, category: type[Warning], *args: Any, **kwargs: Any) -> None:
            if not issubclass(category, ReportWarning):
                default(message, category, *args, **kwargs)
            elif str(message) not in shown:  # a table built twice warns twice about the same record
                shown.add(str(message))
                print(f"warning: {printable(str(message))}", file=sys.stderr, flush=True)

        warnings.simplefilter("always", ReportWarning)
        warnings.showwarning = show
        yield


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: collect runs and trials, write the HTML report, print where it went."""
    cli = parser()
    args = cli.parse_args(argv)
    with _one_line_warnings():
        return _report(args)


def _report(args: argparse.Namespace) -> int:
    from bev360.study.storage import StorageError  # imports optuna, so not at module level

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
    except (UserError, FileNotFoundError, KeyError, ValueError, StorageError) as err:
        _fail(str(err.args[0]) if isinstance(err, KeyError) and err.args else str(err))
    skipped = sum(1 for i in issues if i["kind"] == "skipped")
    if not runs and not trials:
        where = [f"runs folder {', '.join(map(str, runs_dirs))}"] if runs_dirs else []
        where += [f"study {name or '(every study)'} in {redact(storage)}" for storage, name in sources]
        _fail(
            f"nothing to report: no finished run record in {' or '.join(where)}"
            + (f" ({skipped} files skipped, named above)" if skipped else "")
            + "; pass the folder `python -m bev360.train` wrote the runs in (default logs/), or train one first"
        )
    path = render_html(
        runs, trials, args.out, studies=studies, issues=issues, top_k=args.top_k, title=args.title
    )
    print(f"report: {path} ({len(runs)} runs, {count_trials(trials)} trials, {skipped} skipped files)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

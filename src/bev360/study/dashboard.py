"""``python -m bev360.study.dashboard [--storage URL] [--host H] [--port P]``: optuna-dashboard on a study storage.

The storage URL may name its password as ``${oc.env:VAR}``: it is resolved here, inside the process, so the
password never appears on a command line (``ps``), as it would with ``optuna-dashboard URL``. The storage is opened
like the sweeper opens it (``journal:<file>`` included); one that cannot be read is a one-line error, exit 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence


def parser() -> argparse.ArgumentParser:
    """The command line's options."""
    p = argparse.ArgumentParser(
        prog="python -m bev360.study.dashboard", description=(__doc__ or "").split("\n")[0]
    )
    p.add_argument(
        "--storage",
        required=True,
        help="Optuna storage URL (sqlite:///F, journal:F, postgresql://...); a password as '${oc.env:VAR}'",
    )
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default %(default)s)")
    p.add_argument("--port", type=int, default=8080, help="port (default %(default)s)")
    return p


def main(argv: Sequence[str] | None = None, serve: bool = True) -> int:
    """Resolve and open the storage, then serve the dashboard until interrupted (``serve=False``: open only)."""
    from bev360.study.storage import StorageError, display_url, open_storage, resolve_url

    cli = parser()
    args = cli.parse_args(argv)
    try:
        url = resolve_url(args.storage, "--storage")
        storage = open_storage(url)
    except (ValueError, StorageError) as err:
        cli.error(str(err))
    print(f"optuna-dashboard on {display_url(url)}: http://{args.host}:{args.port}/", flush=True)
    if serve:
        import optuna_dashboard

        optuna_dashboard.run_server(storage, host=args.host, port=args.port)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``python -m bev360.data``: generate (synth), check (verify), look at (show), render panoramas of (equirect) and fetch
(download) datasets.

Exit codes: 0 success, 1 a problem with the data or its files (the message says which file and the fix),
2 bad command-line usage.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from typing import Any

from bev360.data import layout
from bev360.data.errors import DatasetDownloadError, DatasetLayoutError
from bev360.errors import USER_ERROR_EXIT, UserError


def _cmd_synth(args: argparse.Namespace) -> int:
    from bev360.data import synthetic

    if args.if_missing and synthetic.is_complete(args.out, args.frames):
        print(f"{args.out}: complete synthetic set of {args.frames} frames already present; nothing to do")
        return 0
    start = time.monotonic()
    root = synthetic.generate(
        args.out,
        args.frames,
        seed=args.seed,
        lidar=args.lidar,
        val_fraction=args.val_fraction,
        image_size=(args.height, 2 * args.height),
        workers=args.workers,
        progress=not args.quiet,
    )
    print(f"{root}: {args.frames} synthetic frames ready ({time.monotonic() - start:.1f} s)")
    return 0


def _class_map_option(entries: Sequence[str] | None) -> dict[str, str | None] | None:
    """``--class-map NAME=GROUP`` entries (an empty GROUP ignores NAME) over the default map; None if none."""
    if not entries:
        return None
    from bev360.data.targets import DEFAULT_CLASS_MAP

    class_map = dict(DEFAULT_CLASS_MAP)
    for entry in entries:
        name, sep, group = entry.partition("=")
        if not sep or not name:
            raise ValueError(
                f"--class-map {entry!r}: expected NAME=GROUP, e.g. car=vehicle (or Van= to ignore)"
            )
        class_map[name] = group or None
    return class_map


def _cmd_verify(args: argparse.Namespace) -> int:
    from bev360.data.verify import verify

    report = verify(
        args.root, args.version, check_md5=not args.no_md5, class_map=_class_map_option(args.class_map)
    )
    print(report.format())
    return 0 if report.ok else 1


def _cmd_show(args: argparse.Namespace) -> int:
    from bev360.data.dataset import Dur360BEVDataset
    from bev360.viz import save_png, show_sample

    dataset = Dur360BEVDataset(
        args.root, split=args.split, version=args.version, target_mode=args.target_mode
    )
    if not -len(dataset) <= args.index < len(dataset):
        print(f"error: --index {args.index} is out of range: the {args.split!r} split of {args.root} has "
              f"{len(dataset)} frames", file=sys.stderr)  # fmt: skip
        return USER_ERROR_EXIT
    item = dataset[args.index]
    labels = layout.read_labels(dataset.layout.label_path(item["stem"]))
    picture = show_sample(item, labels=labels, grid=dataset.grid)
    path = save_png(args.out, picture)
    print(
        f"{path}: frame {item['stem']} ({len(labels)} labelled objects), {picture.shape[1]}×{picture.shape[0]} px"
    )
    return 0


def _cmd_equirect(args: argparse.Namespace) -> int:
    from bev360.data.synthetic.writer import write_equirect

    folder = write_equirect(
        args.root,
        seed=args.seed,
        height=args.height,
        out=args.out,
        frames=args.frames,
        lens_vignetting=args.lens_vignetting,
        progress=not args.quiet,
    )
    count = len(list(folder.glob("*.png")))
    print(f"{folder}: {count} equirectangular panoramas ({2 * args.height}×{args.height} px)")
    return 0


class _RefuseToken(argparse.Action):
    """``download --token``: refused as soon as it is parsed, before anything runs (the token policy)."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: str | Sequence[Any] | None,
        option_string: str | None = None,
    ) -> None:
        from bev360.data.download import TOKEN_ON_COMMAND_LINE

        # The form of every refused input (one `error:` line, exit 2); the token itself is not echoed.
        parser.exit(USER_ERROR_EXIT, f"error: {TOKEN_ON_COMMAND_LINE}\n")


def _cmd_download(args: argparse.Namespace) -> int:
    from bev360.data.download import download
    from bev360.data.verify import verify

    version = args.version or args.version_pos or "initial"
    root = download(version, args.out)  # the token: HF_TOKEN or the stored `hf auth login`
    report = verify(root, version)
    print(report.format())
    return 0 if report.ok else 1


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``python -m bev360.data``."""
    from bev360.data.synthetic import DEFAULT_FRAMES, DEFAULT_ROOT

    parser = argparse.ArgumentParser(prog="python -m bev360.data", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("synth", help="generate (or finish) a synthetic set in the Dur360BEV layout")
    p.add_argument("--out", default=DEFAULT_ROOT, help=f"dataset root to write (default {DEFAULT_ROOT})")
    p.add_argument(
        "--frames", type=int, default=DEFAULT_FRAMES, help=f"number of frames (default {DEFAULT_FRAMES})"
    )
    p.add_argument("--seed", type=int, default=0, help="scene seed; same seed, same bytes (default 0)")
    p.add_argument("--lidar", action="store_true", help="also ray-cast OS1-128 sweeps into ouster_points/")
    p.add_argument("--workers", type=int, default=1, help="parallel processes (default 1)")
    p.add_argument("--val-fraction", type=float, default=0.1, help="size of the held-out block (default 0.1)")
    p.add_argument("--height", type=int, default=640, help="frame height H (width 2H; default 640)")
    p.add_argument(
        "--if-missing", action="store_true", help="do nothing when a complete set is already there"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_synth)

    p = sub.add_parser(
        "verify", help="check layout, frame counts, timestamps, split, label lines and classes, md5 sums"
    )
    p.add_argument("root", help="dataset root")
    p.add_argument("--version", default="initial", choices=layout.VERSIONS)
    p.add_argument("--no-md5", action="store_true", help="skip the md5 check (fast)")
    p.add_argument(
        "--class-map",
        action="append",
        metavar="NAME=GROUP",
        help="add or change one label name of the default class map, as data.class_map does (GROUP vehicle or "
        "pedestrian; empty to ignore the name); repeatable",
    )
    p.set_defaults(func=_cmd_verify)

    p = sub.add_parser(
        "show",
        help="write a PNG: the frame with its projected 3D boxes above labelled BEV panels of its targets "
        "(segmentation with box footprints, centre heatmap, |offset|; metres, range squares, legend)",
    )
    p.add_argument("root", help="dataset root")
    p.add_argument("--index", type=int, default=0, help="item index within --split (default 0)")
    p.add_argument("--out", required=True, help="PNG file to write")
    p.add_argument(
        "--split",
        default="all",
        choices=("train", "val", "test", "all"),
        help="train: the split pickle's training frames; val, test: its held-out block; all (default)",
    )
    p.add_argument("--version", default="initial", choices=layout.VERSIONS)
    p.add_argument("--target-mode", default="legacy", choices=("legacy", "exact"))
    p.set_defaults(func=_cmd_show)

    p = sub.add_parser(
        "equirect",
        help="ray-cast 2:1 equirectangular panoramas of a synthetic set's frames (for predict input_format=equirect)",
    )
    p.add_argument("root", help="a synthetic dataset root (written by `synth`)")
    p.add_argument(
        "--seed", type=int, default=0, help="the seed `synth` used (default 0); checked on frame 0"
    )
    p.add_argument("--height", type=int, default=512, help="panorama height H (width 2H; default 512)")
    p.add_argument("--out", default=None, help="folder for <stem>.png (default ROOT/equirect)")
    p.add_argument("--frames", type=int, default=None, help="only the first N frames (default all)")
    p.add_argument(
        "--lens-vignetting",
        action="store_true",
        help="darken as the frames' lenses do (a panorama stitched without flat-field correction)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_equirect)

    about = (
        "download a release from Hugging Face, then verify it (the token: HF_TOKEN in the environment or "
        "`hf auth login`, never the command line)"
    )
    p = sub.add_parser("download", help=about, description=about)
    p.add_argument(
        "version_pos", nargs="?", choices=layout.VERSIONS, metavar="VERSION", help="same as --version"
    )
    p.add_argument(
        "--version", choices=layout.VERSIONS, default=None, help="initial (default), extended or complete"
    )
    p.add_argument("--out", required=True, help="folder to download and extract into")
    # Kept so that `--token` gets its own refusal rather than "unrecognized arguments"; not shown in --help.
    p.add_argument("--token", nargs="?", action=_RefuseToken, help=argparse.SUPPRESS)
    p.set_defaults(func=_cmd_download)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one subcommand; returns the exit code."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (UserError, DatasetLayoutError, DatasetDownloadError, ValueError, OSError) as err:
        # bad input (a folder, a file, an option): one line, exit 2, as every bev360 command
        print(f"error: {' '.join(str(err).split())}", file=sys.stderr)
        return USER_ERROR_EXIT
    except KeyboardInterrupt:
        print("\ninterrupted; run the same command again to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

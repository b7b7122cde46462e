"""Fetch the Dur360BEV release from Hugging Face, verify, join and safely extract it, and merge releases.

Facts: docs/reference.md#releases-and-download (the release is the gated dataset ``TomEeee/Dur360BEV``
shipped as split ``Dur360BEV_dataset.tar*`` parts, pigz = gzip compressed; complete = initial + extended with
the extended indices offset by max initial index + 1), #quirk-download-ignores-version (the reference script
always downloads ``TomEeee/Dur360BEV`` whatever version is asked) and #quirk-merge-writes-literal-newline (its
merge writes a literal ``\\n``; fixed here).

Version → repository: ``initial`` → ``repo_id`` (default ``TomEeee/Dur360BEV``); ``extended`` →
``extended_repo_id`` (default ``EXTENDED_REPO_ID``, a guess **[unverified]**: pass the real id if it differs);
``complete`` → both, then ``merge_datasets``. Only ``download`` touches the network, and only when called.

The token (the release is gated) is the one ``huggingface_hub`` finds itself: ``HF_TOKEN`` in the environment,
else the login ``hf auth login`` stored. It is never taken from the command line (``TOKEN_POLICY``).
"""

from __future__ import annotations

import os
import re
import shutil
import tarfile
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path, PurePosixPath

import numpy as np

from bev360.data import layout
from bev360.data.errors import DatasetDownloadError, UnsafeArchiveError

DEFAULT_REPO_ID = "TomEeee/Dur360BEV"
#: Hugging Face id of Dur360BEV-Extended [unverified]; configurable through ``download(extended_repo_id=...)``.
EXTENDED_REPO_ID = "TomEeee/Dur360BEV-Extended"
PART_PATTERN = "Dur360BEV_dataset.tar*"
#: Where the Hugging Face token comes from (the one token policy); every message about the token says this.
TOKEN_POLICY = "set HF_TOKEN=... in the environment or run `hf auth login` once"
_GATED_HELP = (
    "Dur360BEV is a gated Hugging Face dataset: open https://huggingface.co/datasets/{repo} , accept its terms, "
    "then " + TOKEN_POLICY + " (a token is never taken from the command line)."
)
#: The refusal of ``python -m bev360.data download --token ...`` (one line; the token itself is never echoed).
TOKEN_ON_COMMAND_LINE = (
    "--token is refused: a token on the command line stays in the shell history and shows in the process list; "
    + TOKEN_POLICY
    + ", then run the same command without --token"
)


# ---------------------------------------------------------------------------------------------- network
def _snapshot(repo_id: str, dest: Path, revision: str | None) -> Path:
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import GatedRepoError, HfHubHTTPError, RepositoryNotFoundError

    try:
        # local_dir keeps per-file metadata, so an interrupted download resumes instead of restarting.
        path = snapshot_download(
            repo_id,
            repo_type="dataset",
            revision=revision,
            local_dir=dest,
            allow_patterns=[PART_PATTERN, "*md5*"],
        )
    except (GatedRepoError, RepositoryNotFoundError) as err:
        raise DatasetDownloadError(
            f"cannot access {repo_id}: {type(err).__name__}. " + _GATED_HELP.format(repo=repo_id)
        ) from err
    except HfHubHTTPError as err:
        status = getattr(getattr(err, "response", None), "status_code", None)
        if status in (401, 403):
            raise DatasetDownloadError(
                f"HTTP {status} from {repo_id}. " + _GATED_HELP.format(repo=repo_id)
            ) from err
        raise DatasetDownloadError(f"download of {repo_id} failed: {err}") from err
    return Path(path)


def _find_dataset_root(folder: Path) -> Path:
    candidates = sorted(
        {p.parent.parent for p in folder.rglob("data") if p.is_dir() and p.parent.name == "image"}
    )
    if len(candidates) != 1:
        raise DatasetDownloadError(
            f"expected exactly one dataset root (a folder holding image/data) under {folder}, found "
            f"{[str(c) for c in candidates] or 'none'}"
        )
    return candidates[0]


def download(
    version: str,
    out: str | Path,
    *,
    repo_id: str = DEFAULT_REPO_ID,
    revision: str | None = None,
    extended_repo_id: str = EXTENDED_REPO_ID,
    keep_archives: bool = False,
) -> Path:
    """Download, verify, join and extract one release into ``out``; returns the dataset root.

    The token is ``HF_TOKEN`` or the stored ``hf auth login`` (``TOKEN_POLICY``), never an argument; the options
    are keyword-only, so a token passed where it used to go is refused, not taken for ``repo_id``.
    """
    if version not in layout.VERSIONS:
        raise ValueError(f"unknown dataset version {version!r}; expected one of {layout.VERSIONS}")
    out = Path(out)
    if version == "complete":
        initial, extended = (
            download(
                part,
                out / part,
                repo_id=repo_id,
                revision=revision,
                extended_repo_id=extended_repo_id,
                keep_archives=keep_archives,
            )
            for part in ("initial", "extended")
        )
        return merge_datasets(initial, extended, out / "complete")
    repo = repo_id if version == "initial" else extended_repo_id
    snapshot = _snapshot(repo, out / "archives", revision)
    parts = sorted(snapshot.glob(PART_PATTERN), key=_part_key)
    if not parts:
        raise DatasetDownloadError(f"{repo} has no {PART_PATTERN} files (looked in {snapshot})")
    md5_files = [p for p in snapshot.iterdir() if p.is_file() and "md5" in p.name.lower()]
    if md5_files:
        check_parts_md5(parts, md5_files[0])
    else:
        warnings.warn(
            f"{repo} ships no md5 list for its archive parts; they were not checksummed", stacklevel=2
        )
    archive = parts[0] if len(parts) == 1 else join_parts(parts, out / "Dur360BEV_dataset.tar.gz")
    extracted = safe_extract(archive, out / "extracted")
    if not keep_archives:
        if archive not in parts:
            archive.unlink()
        shutil.rmtree(out / "archives", ignore_errors=True)
    root = _find_dataset_root(extracted)
    layout.check_layout(root, version)
    return root


# ---------------------------------------------------------------------------------------------- parts
def _part_key(path: Path) -> list[object]:
    # Natural order, so numeric suffixes sort as numbers ("…part2" before "…part10") and "aa" < "ab" still holds.
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", Path(path).name)]


def check_parts_md5(parts: Sequence[str | Path], md5_file_or_dict: str | Path | Mapping[str, str]) -> None:
    """Raise DatasetDownloadError unless every part's md5 matches the list (keyed by file name)."""
    if isinstance(md5_file_or_dict, Mapping):
        expected = {Path(k).name: v.lower() for k, v in md5_file_or_dict.items()}
    else:
        expected = {Path(k).name: v for k, v in layout.read_md5sums(md5_file_or_dict).items()}
    problems = []
    for part in map(Path, parts):
        if part.name not in expected:
            problems.append(f"{part.name}: no checksum listed")
        elif not part.is_file():
            problems.append(f"{part.name}: missing")
        elif (digest := layout.file_md5(part)) != expected[part.name]:
            problems.append(f"{part.name}: md5 {digest}, expected {expected[part.name]}")
    if problems:
        raise DatasetDownloadError(
            "archive parts failed the md5 check (delete them and download again):\n  " + "\n  ".join(problems)
        )


def join_parts(parts: Sequence[str | Path], dest: str | Path) -> Path:
    """Concatenate split archive parts in suffix order into ``dest`` (streamed; written atomically)."""
    paths = sorted((Path(p) for p in parts), key=_part_key)
    dest = Path(dest)
    if not paths:
        raise DatasetDownloadError("join_parts got no parts")
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        raise DatasetDownloadError(f"archive parts missing: {missing}")
    if any(p.resolve() == dest.resolve() for p in paths):
        raise DatasetDownloadError(f"join destination {dest} is one of the parts")
    dest.parent.mkdir(parents=True, exist_ok=True)
    partial = dest.with_name(dest.name + ".partial")
    with open(partial, "wb") as out:
        for part in paths:
            with open(part, "rb") as src:
                shutil.copyfileobj(src, out, length=8 << 20)
    os.replace(partial, dest)
    return dest


# ---------------------------------------------------------------------------------------------- extraction
def _inside(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


def _check_member(member: tarfile.TarInfo, out: Path) -> None:
    name = member.name
    if PurePosixPath(name).is_absolute() or name.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", name):
        raise UnsafeArchiveError(f"refusing absolute path {name!r} in the archive")
    target = (out / name).resolve()
    if not _inside(target, out):
        raise UnsafeArchiveError(f"refusing {name!r}: it would be written outside {out}")
    if member.issym():
        link = member.linkname
        if os.path.isabs(link) or not _inside((target.parent / link).resolve(), out):
            raise UnsafeArchiveError(f"refusing symlink {name!r} -> {link!r}: it points outside {out}")
    elif member.islnk():
        if os.path.isabs(member.linkname) or not _inside((out / member.linkname).resolve(), out):
            raise UnsafeArchiveError(
                f"refusing hard link {name!r} -> {member.linkname!r}: it points outside {out}"
            )
    elif not (member.isfile() or member.isdir()):
        raise UnsafeArchiveError(f"refusing {name!r}: device, FIFO or other special file")


def safe_extract(tar_path: str | Path, out_dir: str | Path) -> Path:
    """Extract a (gzip) tar into ``out_dir``, refusing members that escape it or are special files."""
    tar_path, out = Path(tar_path), Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    out = out.resolve()
    try:
        tar = tarfile.open(tar_path, "r:*")
    except (tarfile.TarError, OSError) as err:
        raise DatasetDownloadError(f"{tar_path} is not a readable tar archive: {err}") from err
    with tar:
        # One pass over the archive: gzip streams cannot seek back cheaply, so check and extract member by member.
        for member in tar:
            _check_member(member, out)
            if hasattr(tarfile, "data_filter"):
                tar.extract(member, out, filter="data")
            else:  # Python without extraction filters: the checks above are the only guard
                tar.extract(member, out)
    return out


# ---------------------------------------------------------------------------------------------- merge
def _copy_or_move(src: Path, dst: Path, move: bool) -> None:
    if dst.exists():
        if layout.file_md5(src) != layout.file_md5(dst):
            raise DatasetDownloadError(
                f"merge conflict: {dst} already exists with different content than {src}"
            )
        return
    dst.parent.mkdir(parents=True, exist_ok=True)
    if move:
        shutil.move(src, dst)
    else:
        shutil.copy2(src, dst)


def merge_datasets(
    initial_root: str | Path, extended_root: str | Path, out_root: str | Path, move: bool = False
) -> Path:
    """Build the ``complete`` release in ``out_root`` from the initial and extended roots; returns ``out_root``."""
    src_i, src_e, out = (
        layout.Layout(Path(initial_root)),
        layout.Layout(Path(extended_root)),
        layout.Layout(Path(out_root)),
    )
    stems_i = layout.check_layout(src_i.root, "initial")
    stems_e = layout.check_layout(src_e.root, "extended")
    split_i = layout.read_split(src_i.split_path("initial"))
    split_e = layout.read_split(src_e.split_path("extended"))
    offset = int(max(split_i["train_indices"].max(initial=-1), split_i["test_indices"].max(initial=-1))) + 1
    if offset != len(stems_i):
        # In the complete listing extended frames sit after all initial ones, so the offset must equal that count.
        raise DatasetDownloadError(
            f"{src_i.split_path('initial')} covers positions up to {offset - 1} but {src_i.root} has "
            f"{len(stems_i)} initial frames; the complete indices would point at the wrong frames"
        )
    same_as_initial = out.root.resolve() == src_i.root.resolve() if out.root.exists() else False

    timestamps = {}
    for modality in layout.MODALITIES:
        has = [src.timestamps_path(modality).is_file() for src in (src_i, src_e)]
        if any(has) and not all(has):
            raise DatasetDownloadError(
                f"only one of the two releases has {modality}/timestamps.txt; cannot merge"
            )
        if all(has):
            timestamps[modality] = layout.read_timestamps(
                src_i.timestamps_path(modality)
            ) + layout.read_timestamps(src_e.timestamps_path(modality))
    for src, stems in ((src_i, stems_i), (src_e, stems_e)):
        if src is src_i and same_as_initial:
            continue
        for modality in layout.MODALITIES:
            if not src.data_dir(modality).is_dir():
                continue
            for s in stems:
                path = src.frame_path(modality, s)
                if path.is_file():
                    _copy_or_move(path, out.frame_path(modality, s), move)
    for modality, lines in timestamps.items():
        # Real newlines (reference bug: docs/reference.md#quirk-merge-writes-literal-newline).
        layout.write_timestamps(out.timestamps_path(modality), lines)
    for modality in ("labels", "ouster_points", "oxts"):
        fmt = src_i.dataformat_path(modality)
        if fmt.is_file() and not same_as_initial:
            shutil.copy2(fmt, out.dataformat_path(modality))
    out.metadata_dir().mkdir(parents=True, exist_ok=True)
    if not same_as_initial:
        for path in (src_i.os1_path(), src_i.split_path("initial")):
            if path.is_file():
                shutil.copy2(path, out.metadata_dir() / path.name)
    shutil.copy2(src_e.split_path("extended"), out.split_path("extended"))
    layout.write_split(
        out.split_path("complete"),
        np.concatenate((split_i["train_indices"], split_e["train_indices"] + offset)),
        np.concatenate((split_i["test_indices"], split_e["test_indices"] + offset)),
    )

    # md5 list: the union of both releases' lists, re-hashed for the files the merge rewrote.
    entries: dict[str, str] = {}
    for src in (src_e, src_i):
        if src.md5_path().is_file():
            entries.update(layout.read_md5sums(src.md5_path()))
    rewritten = [out.timestamps_path(m) for m in timestamps] + [
        out.split_path("extended"),
        out.split_path("complete"),
    ]
    for path in rewritten:
        entries[path.relative_to(out.root).as_posix()] = layout.file_md5(path)
    out.md5_path().write_text(
        "".join(f"{d}  {rel}\n" for rel, d in sorted(entries.items())), encoding="utf-8"
    )
    layout.check_layout(out.root, "complete")
    return out.root

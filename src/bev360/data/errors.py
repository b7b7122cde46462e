"""Exceptions and warnings of the data layer: bad dataset trees, bad files, failed frames, bad downloads."""

from __future__ import annotations

from pathlib import Path

from bev360.errors import UserError

#: The official tree (docs/reference.md#directory-tree), shown in every layout error so the fix is obvious.
EXPECTED_TREE = """\
<root>/
  image/          data/NNNNNNNNNN.png, timestamps.txt
  labels/         data/NNNNNNNNNN.txt, timestamps.txt, dataformat.txt
  ouster_points/  data/NNNNNNNNNN.bin, timestamps.txt, dataformat.txt   (only needed with LiDAR)
  oxts/           data/NNNNNNNNNN.txt, timestamps.txt, dataformat.txt   (only needed with oxts)
  metadata/       dataset_indices.pkl (ext: dataset_ext_indices.pkl, comp: dataset_comp_indices.pkl), os1.json
  md5sums.txt"""

#: The one-line hint of a layout error: where the tree is described and how to get a data set in it.
LAYOUT_HINT = (
    "a data set root holds image/, labels/ and metadata/dataset_indices.pkl (docs/reference.md#directory-tree); "
    "make one with `python -m bev360.data synth --out <dir>` or download the real one with "
    "`python -m bev360.data download --out <dir>` and use data=dur360bev data.root=<dir>"
)

#: How to obtain a dataset in that tree (the help text of the data commands).
HOW_TO_GET_DATA = """\
Get the data with one of:
  python -m bev360.data download initial --out <dir>     (Hugging Face TomEeee/Dur360BEV, gated: accept the terms
                                                          and run `hf auth login` or set HF_TOKEN)
  python -m bev360.data synth --out <dir> --frames 240   (synthetic frames in the same layout)"""


class DatasetLayoutError(UserError):
    """A dataset root does not follow the Dur360BEV layout (missing or inconsistent files)."""

    def __init__(self, problem: str, root: str | Path | None = None, hint: bool = True) -> None:
        self.problem = problem
        self.root = None if root is None else Path(root)
        text = problem if root is None or str(root) in problem else f"{problem} (dataset root: {root})"
        super().__init__(f"{text}; {LAYOUT_HINT}" if hint else text)


class DatasetFormatError(DatasetLayoutError, ValueError):
    """One file of the dataset is present but malformed (names the file and, for text, the line)."""

    def __init__(self, path: str | Path, problem: str, line: int | None = None) -> None:
        self.path = Path(path)
        self.line = line
        where = f"{path}" if line is None else f"{path}, line {line}"
        super().__init__(f"{where}: {problem}", hint=False)


class FrameLoadError(DatasetLayoutError):
    """One frame could not be read, decoded or rasterised: names the frame's stem, its split and the file.

    The dataset raises it from the original error (``__cause__``). It can also be built from its message alone,
    which is how a DataLoader worker's error is raised again in the main process.
    """

    def __init__(
        self,
        message: str,
        *,
        stem: str | None = None,
        split: str | None = None,
        path: str | Path | None = None,
        index: int | None = None,
    ) -> None:
        self.stem, self.split, self.index = stem, split, index
        self.path = None if path is None else Path(path)
        super().__init__(message, hint=False)


class UnknownLabelClassWarning(UserWarning):
    """Label files name classes that the class map (``data.class_map``) does not know; they were ignored."""


class DatasetDownloadError(UserError, RuntimeError):
    """Downloading, verifying, joining, extracting or merging the release archives failed."""


class UnsafeArchiveError(DatasetDownloadError):
    """A tar member would write outside the output folder or is not a regular file/directory/safe link."""

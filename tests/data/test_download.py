import io
import tarfile

import numpy as np
import pytest

from bev360.data import layout
from bev360.data.download import check_parts_md5, download, join_parts, merge_datasets, safe_extract
from bev360.data.errors import DatasetDownloadError, UnsafeArchiveError
from helpers.data import write_dataset


def _tar_of(folder, dest, arcname="Dur360BEV_Dataset"):
    with tarfile.open(dest, "w:gz") as tar:
        tar.add(folder, arcname=arcname)
    return dest


def _split_bytes(path, n_parts, suffixes):
    data = path.read_bytes()
    step = -(-len(data) // n_parts)
    parts = []
    for k in range(n_parts):
        part = path.with_name(f"Dur360BEV_dataset.tar.{suffixes[k]}")
        part.write_bytes(data[k * step : (k + 1) * step])
        parts.append(part)
    return parts


def test_parts_md5_join_extract_round_trip(tmp_path):
    src = write_dataset(tmp_path / "src", n_frames=4, val=(1, 1))
    archive = _tar_of(src, tmp_path / "whole.tar.gz")
    parts = _split_bytes(archive, 3, ["aa", "ab", "ac"])
    sums = {p.name: layout.file_md5(p) for p in parts}
    md5_file = tmp_path / "parts.md5"
    md5_file.write_text("".join(f"{v}  {k}\n" for k, v in sums.items()))
    check_parts_md5(parts, md5_file)
    check_parts_md5(parts, sums)
    joined = join_parts(list(reversed(parts)), tmp_path / "joined.tar.gz")  # order comes from the suffixes
    assert joined.read_bytes() == archive.read_bytes()
    out = safe_extract(joined, tmp_path / "out")
    root = out / "Dur360BEV_Dataset"
    assert layout.check_layout(root) == [layout.stem(k) for k in range(4)]
    assert layout.check_md5sums(root) == []


def test_join_sorts_numeric_suffixes_naturally(tmp_path):
    parts = []
    for k in (10, 2, 1):
        p = tmp_path / f"Dur360BEV_dataset.tar.part{k}"
        p.write_bytes(f"<{k}>".encode())
        parts.append(p)
    assert join_parts(parts, tmp_path / "j").read_bytes() == b"<1><2><10>"
    with pytest.raises(DatasetDownloadError, match="missing"):
        join_parts([tmp_path / "nope"], tmp_path / "j2")


def test_md5_mismatch_names_the_part(tmp_path):
    a, b = tmp_path / "Dur360BEV_dataset.tar.aa", tmp_path / "Dur360BEV_dataset.tar.ab"
    a.write_bytes(b"one")
    b.write_bytes(b"two")
    sums = {a.name: layout.file_md5(a), b.name: layout.file_md5(a)}
    with pytest.raises(DatasetDownloadError, match=r"tar\.ab: md5"):
        check_parts_md5([a, b], sums)
    with pytest.raises(DatasetDownloadError, match="no checksum"):
        check_parts_md5([a, b], {a.name: layout.file_md5(a)})


def _tar_with(path, members):
    with tarfile.open(path, "w:gz") as tar:
        for info, data in members:
            tar.addfile(info, io.BytesIO(data) if data is not None else None)
    return path


def _file(name, data=b"x"):
    info = tarfile.TarInfo(name)
    info.size = len(data)
    return info, data


def _link(name, target, kind=tarfile.SYMTYPE):
    info = tarfile.TarInfo(name)
    info.type = kind
    info.linkname = target
    return info, None


@pytest.mark.parametrize(
    "member, what",
    [
        (_file("../evil"), "outside"),
        (_file("ok/../../evil"), "outside"),
        (_file("/tmp/evil_abs"), "absolute"),
        (_link("root/link", "/etc/passwd"), "symlink"),
        (_link("root/link", "../../../etc"), "symlink"),
        (_link("root/hard", "../outside", tarfile.LNKTYPE), "hard link"),
    ],
)
def test_safe_extract_refuses_escapes(tmp_path, member, what):
    archive = _tar_with(tmp_path / "bad.tar.gz", [member])
    out = tmp_path / "deep" / "out"
    with pytest.raises(UnsafeArchiveError, match=what):
        safe_extract(archive, out)
    assert not (tmp_path / "deep" / "evil").exists() and not (tmp_path / "evil").exists()


def test_safe_extract_refuses_device_files(tmp_path):
    info = tarfile.TarInfo("dev/null2")
    info.type = tarfile.CHRTYPE
    archive = _tar_with(tmp_path / "dev.tar.gz", [(info, None)])
    with pytest.raises(UnsafeArchiveError, match="device"):
        safe_extract(archive, tmp_path / "out")


def test_safe_extract_allows_internal_links(tmp_path):
    archive = _tar_with(tmp_path / "ok.tar.gz", [_file("d/a.txt", b"hi"), _link("d/b.txt", "a.txt")])
    out = safe_extract(archive, tmp_path / "out")
    assert (out / "d" / "b.txt").read_bytes() == b"hi"


def test_safe_extract_rejects_non_archives(tmp_path):
    (tmp_path / "x.tar").write_bytes(b"definitely not a tar")
    with pytest.raises(DatasetDownloadError, match="not a readable tar"):
        safe_extract(tmp_path / "x.tar", tmp_path / "out")


def test_merge_offsets_indices_and_appends_timestamps(tmp_path):
    initial = write_dataset(tmp_path / "initial", n_frames=5, val=(3, 2), lidar=True)
    extended = write_dataset(tmp_path / "extended", n_frames=4, val=(0, 1), version="extended", lidar=True)
    out = merge_datasets(initial, extended, tmp_path / "complete")
    stems = layout.check_layout(out, "complete", require_lidar=True)
    assert stems == [layout.stem(k) for k in range(5)] + [layout.stem(10**9 + k) for k in range(4)]
    split = layout.read_split(layout.Layout(out).split_path("complete"))
    np.testing.assert_array_equal(split["train_indices"], [0, 1, 2, 6, 7, 8])
    np.testing.assert_array_equal(split["test_indices"], [3, 4, 5])
    # Offset indices point at the same frames as in the extended release.
    assert stems[5] == "1000000000"
    ts = layout.Layout(out).timestamps_path("image").read_text()
    # Real newlines (reference bug: docs/reference.md#quirk-merge-writes-literal-newline).
    assert ts.count("\n") == 9 and "\\n" not in ts
    assert (
        layout.read_timestamps(layout.Layout(out).timestamps_path("labels"))[5]
        == layout.read_timestamps(layout.Layout(extended).timestamps_path("labels"))[0]
    )
    assert layout.check_md5sums(out) == []
    assert len(layout.check_layout(out, "initial")) == 5 and len(layout.check_layout(out, "extended")) == 4
    assert (layout.Layout(initial).image_path(layout.stem(0))).is_file()  # copy, not move, by default


def test_merge_refuses_initial_split_not_covering_all_frames(tmp_path):
    initial = write_dataset(tmp_path / "initial", n_frames=5, val=(2, 1))
    layout.write_split(layout.Layout(initial).split_path(), [0, 1], [2])
    extended = write_dataset(tmp_path / "extended", n_frames=2, val=(0, 1), version="extended")
    with pytest.raises(DatasetDownloadError, match="5 initial frames"):
        merge_datasets(initial, extended, tmp_path / "complete")


# ---------------------------------------------------------------------------------------------- the token policy
@pytest.mark.parametrize(
    "argv",
    [
        ["--out", "somewhere", "--token", "hf_SECRET"],
        ["initial", "--token=hf_SECRET", "--out", "somewhere"],
        ["--tok", "hf_SECRET"],  # an abbreviation argparse expands to --token
        ["--token"],
    ],
)
def test_a_token_on_the_command_line_is_refused_in_one_line_before_anything_runs(monkeypatch, capsys, argv):
    import bev360.data.download as download_module
    from bev360.data.__main__ import main

    calls = []
    monkeypatch.setattr(download_module, "download", lambda *a, **k: calls.append((a, k)))
    with pytest.raises(SystemExit, match="^2$"):
        main(["download", *argv])
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: --token is refused")
    assert "HF_TOKEN" in err and "`hf auth login`" in err and "hf_SECRET" not in err
    assert calls == []


def test_the_download_takes_the_token_huggingface_hub_finds_and_its_refusal_names_both_sources(
    monkeypatch, tmp_path
):
    import huggingface_hub
    from huggingface_hub.errors import GatedRepoError

    seen = {}

    def gated(repo_id, **kwargs):
        seen.update(kwargs, repo_id=repo_id)
        # the error without an HTTP response: only its type is used, and its constructor differs between releases
        raise GatedRepoError.__new__(GatedRepoError, "403 gated")

    monkeypatch.setattr(huggingface_hub, "snapshot_download", gated)
    with pytest.raises(
        DatasetDownloadError, match=r"HF_TOKEN=\.\.\. in the environment or run `hf auth login`"
    ):
        download("initial", tmp_path)
    assert seen["repo_id"] == "TomEeee/Dur360BEV"
    assert "token" not in seen  # huggingface_hub's own lookup: HF_TOKEN, else the stored login


def test_download_takes_no_token_argument(tmp_path):
    with pytest.raises(TypeError, match="unexpected keyword argument 'token'"):
        download("initial", tmp_path, token="hf_SECRET")
    # the options are keyword-only: a token where it used to go is refused, not taken for repo_id
    with pytest.raises(TypeError, match="positional argument"):
        download("initial", tmp_path, "hf_SECRET")

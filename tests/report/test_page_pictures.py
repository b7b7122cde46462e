"""The report page's pictures people look at: each BEV thumbnail links to its picture at full size, and the γ
plots' interval whiskers stay inside the 0–100 % an IoU can take."""

from __future__ import annotations

import base64
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest
from matplotlib.axes import Axes

from bev360 import report as R
from bev360.report.page import picture_full_uri
from bev360.report.plots import whiskers
from helpers import report_fixtures as fx

DATA_PNG = "data:image/png;base64,"


class _Links(HTMLParser):
    """Every ``<img class="bev">`` with the ``href`` of the ``<a>`` it sits in (None outside a link)."""

    def __init__(self) -> None:
        super().__init__()
        self.images: list[tuple[str, str | None]] = []
        self._links: list[str | None] = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "a":
            self._links.append(a.get("href"))
        elif tag == "img" and a.get("class") == "bev":
            self.images.append((a["src"], self._links[-1] if self._links else None))

    def handle_endtag(self, tag):
        if tag == "a" and self._links:
            self._links.pop()


def _decode(uri: str) -> bytes:
    assert uri.startswith(DATA_PNG), uri[:40]
    return base64.b64decode(uri[len(DATA_PNG) :])


def _pixels(png: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)


def test_each_bev_picture_links_to_its_file_at_full_size(tmp_path: Path):
    fx.write_runs(tmp_path / "logs", pictures=3, bad=False)
    runs = R.collect_runs(tmp_path / "logs", [])
    files = sorted({r["bev_picture"] for r in runs if r.get("bev_picture")})
    assert len(files) == 3
    # One picture as wide as a real validation picture (1638 × 416), far above the thumbnail's side.
    wide = np.random.default_rng(0).integers(0, 255, (416, 1638, 3), dtype=np.uint8)
    assert cv2.imwrite(files[0], wide)
    page = R.render_html(runs, [], tmp_path / "r" / "index.html").read_text()
    links = _Links()
    links.feed(page)
    assert len(links.images) == 3
    linked = set()
    for src, href in links.images:
        assert href is not None, "a BEV picture is not a link"
        full = _decode(href)
        # The link is the picture file itself, byte for byte; the thumbnail is its downscaled copy.
        (path,) = [f for f in files if Path(f).read_bytes() == full]
        linked.add(path)
        thumb, original = _pixels(_decode(src)), cv2.imread(path)
        assert max(thumb.shape[:2]) == R.PICTURE_MAX_SIDE < max(original.shape[:2])
        w, h = original.shape[1], original.shape[0]
        assert f"full size {w} × {h} px" in page
    assert linked == set(files)  # each file once, none left without its link
    assert 'class="bev-full"' in page and "URL.createObjectURL" in page  # the script that opens a link


def test_a_picture_not_stored_as_png_is_linked_as_png_with_the_same_pixels(tmp_path: Path):
    img = np.zeros((40, 90, 3), np.uint8)
    img[:, 30:] = (0, 0, 255)
    path = tmp_path / "bev.bmp"  # lossless, and not PNG bytes
    assert cv2.imwrite(str(path), img)
    uri, size = picture_full_uri(str(path))
    assert size == (90, 40)
    np.testing.assert_array_equal(_pixels(_decode(uri)), img)
    (tmp_path / "broken.png").write_bytes(b"not a picture")
    with pytest.raises(ValueError, match="not a readable image"):
        picture_full_uri(str(tmp_path / "broken.png"))


@pytest.mark.parametrize(
    "mean, ci, expected",
    [(0.30, 0.02, (2.0, 2.0)), (0.01, 0.05, (1.0, 5.0)), (0.99, 0.05, (5.0, 1.0)), (0.0, 0.0, (0.0, 0.0))],
    ids=["inside", "below-0", "above-100", "zero"],
)
def test_whiskers_are_the_interval_clipped_to_0_and_100_percent(mean, ci, expected):
    assert whiskers(mean, ci) == pytest.approx(expected)


def test_whiskers_of_a_single_run_are_not_drawn():
    assert all(np.isnan(whiskers(0.3, None)))


def test_plotted_whiskers_never_leave_0_to_100_percent(monkeypatch):
    # γ = 1: IoU 0, 0 and 3 % → mean 1 %, its 95 % interval ±4.3 % reaches below 0; γ = 2: the mirror near 100 %.
    runs = [
        {
            "iou_100": v,
            "iou_50": v,
            "iou_20": v,
            "params_m": 8.4,
            "sampler": "dense",
            "backbone": "r18",
            "loss": "focal",
        }
        | {"gamma": g, "seed": s}
        for g, values in ((1.0, (0.0, 0.0, 0.03)), (2.0, (1.0, 1.0, 0.97)), (3.0, (0.4, 0.42, 0.44)))
        for s, v in enumerate(values)
    ]
    table = R.gamma_table(runs)
    (config,) = table.configs
    low = table.cell(1.0, config, "iou_100")
    high = table.cell(2.0, config, "iou_100")
    assert (
        low.mean - low.ci < 0 < low.mean and high.mean + high.ci > 1
    )  # the premise: raw intervals leave [0, 1]
    drawn = []
    errorbar = Axes.errorbar

    def spy(self, *args, **kwargs):
        drawn.append(errorbar(self, *args, **kwargs))
        return drawn[-1]

    monkeypatch.setattr(Axes, "errorbar", spy)
    R.gamma_plot_svg(table, "iou_100")
    (container,) = drawn
    (bars,) = container.lines[2]
    ends = {round(seg[0][0], 6): sorted((seg[0][1], seg[1][1])) for seg in bars.get_segments()}
    assert sorted(ends) == [1.0, 2.0, 3.0]
    assert ends[1.0] == pytest.approx([0.0, 100 * (low.mean + low.ci)])  # clipped at 0 %, the top as computed
    assert ends[2.0] == pytest.approx([100 * (high.mean - high.ci), 100.0])  # clipped at 100 %
    mid = table.cell(3.0, config, "iou_100")
    assert ends[3.0] == pytest.approx([100 * (mid.mean - mid.ci), 100 * (mid.mean + mid.ci)])  # untouched

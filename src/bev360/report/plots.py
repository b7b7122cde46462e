"""The report's figures, drawn by Matplotlib as inline SVG: IoU per range against γ, efficiency against parameters.

Each function returns one ``<svg class="plot" data-plot=NAME>`` element, ready to sit in the page or in a
notebook cell (``IPython.display.SVG``). Text stays text (``svg.fonttype: none``) and every id inside a figure
is salted with its name, so several figures can share one HTML document without their ids colliding.
The points of configuration ``i`` sit in the group ``<g id="NAME-s<i>">``, one ``<use>`` each, and the error
bars of the γ plots (95 % intervals of the mean, clipped to the 0–100 % an IoU can take) in
``<g id="NAME-e<i>">``, one path each.
"""

from __future__ import annotations

import io
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

import matplotlib as mpl
from markupsafe import Markup, escape
from matplotlib.figure import Figure

from bev360.report.records import IOU_KEYS
from bev360.report.tables import RANGE_LABELS, GammaTable, config_key, config_label, configs_of

if TYPE_CHECKING:
    from matplotlib.typing import RcKeyType  # matplotlib >= 3.8

#: Okabe-Ito: distinguishable for colour-blind readers and in greyscale print.
PALETTE = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#7F7F00", "#000000")
#: Figure width in inches; SVG maps 72 pt to the inch and browsers draw a pt as 4/3 px, so about 420 px.
WIDTH_IN = 4.4
_STYLE: dict[RcKeyType, Any] = {
    "font.size": 9,
    "axes.titlesize": 10,
    "axes.titleweight": "bold",
    "axes.grid": True,
    "grid.color": "#e6e6e6",
    "axes.edgecolor": "#999999",
    "axes.spines.top": False,
    "axes.spines.right": False,
    "legend.frameon": False,
    "svg.fonttype": "none",
}
#: No <metadata> block: the date would make every page differ, the creator line only adds bytes.
_NO_METADATA = {"Creator": None, "Date": None, "Format": None, "Type": None}


def colour(i: int) -> str:
    """The colour of configuration ``i``, the same in every figure of a report."""
    return PALETTE[i % len(PALETTE)]


def _plain(text: str) -> str:
    # Matplotlib reads $…$ as mathtext; labels come from run records and are shown as written.
    return text.replace("$", r"\$")


@contextmanager
def _style(name: str) -> Iterator[None]:
    # rcParams are read when artists are made and when the SVG is written, so both happen inside.
    with mpl.rc_context({**_STYLE, "svg.hashsalt": name}):
        yield


def _svg(fig: Figure, name: str, label: str) -> Markup:
    """The figure as one inline <svg> element, tagged with its plot name (the XML prologue dropped)."""
    buf = io.StringIO()
    fig.savefig(buf, format="svg", metadata=_NO_METADATA)
    text = buf.getvalue()
    svg = text[text.index("<svg") :]
    attrs = f' class="plot" data-plot="{escape(name)}" role="img" aria-label="{escape(label)}"'
    return Markup(svg.replace("<svg", "<svg" + attrs, 1))


def whiskers(mean: float, ci: float | None) -> tuple[float, float]:
    """The (below, above) lengths of an IoU error bar in percent: the interval ``mean ± ci`` (fractions) clipped
    to [0, 100] %, which an IoU cannot leave; NaN (no bar drawn) for a single run."""
    if ci is None:
        return float("nan"), float("nan")
    centre = 100 * mean
    return centre - max(0.0, centre - 100 * ci), min(100.0, centre + 100 * ci) - centre


def _empty(name: str, title: str, message: str) -> Markup:
    fig = Figure(figsize=(WIDTH_IN, 1.0))
    fig.suptitle(title, fontsize=10, fontweight="bold")
    fig.text(0.5, 0.35, message, ha="center", color="#888888")
    return _svg(fig, name, title)


def gamma_plot_svg(table: GammaTable, key: str = "iou_100") -> Markup:
    """An SVG line plot of one range's IoU (%) against γ, a line per configuration; the error bars are the 95 %
    interval of the mean over seeds (Student t, ``Cell.ci``) clipped to [0, 100] % (``whiskers``), the figure's
    question being whether a γ effect exceeds seed noise."""
    if key not in IOU_KEYS:
        raise ValueError(f"gamma_plot_svg: key must be one of {IOU_KEYS}, got {key!r}")
    name, title = f"gamma-{key}", f"{RANGE_LABELS[key]} against focal-loss γ"
    series = [
        (i, c, [(g, cell) for g in table.gammas if isinstance(g, float) and (cell := table.cell(g, c, key))])
        for i, c in enumerate(table.configs)
    ]
    with _style(name):
        if not any(points for _, _, points in series):
            return _empty(name, title, "no runs with a recorded γ")
        fig = Figure(figsize=(WIDTH_IN, 3.1 + 0.18 * len(series)), layout="constrained")
        ax = fig.add_subplot()
        for i, c, points in series:
            if not points:
                continue
            # NaN error bars are not drawn: a single run has no spread to show.
            below, above = zip(*(whiskers(cell.mean, cell.ci) for _, cell in points), strict=True)
            drawn = ax.errorbar(
                [g for g, _ in points],
                [100 * cell.mean for _, cell in points],
                yerr=[list(below), list(above)],
                color=colour(i),
                marker="o",
                markersize=5,
                markeredgecolor="white",
                linewidth=2,
                capsize=3,
                label=_plain(table.config_labels[c]),
            )
            drawn.lines[0].set_gid(f"{name}-s{i}")
            for bars in drawn.lines[2]:  # the interval bars, findable per configuration in the SVG too
                bars.set_gid(f"{name}-e{i}")
        ax.set(title=title, xlabel="focal-loss γ", ylabel=f"{RANGE_LABELS[key]} (%), mean and 95 % interval")
        fig.legend(loc="outside lower center")
        return _svg(fig, name, title)


def efficiency_plot_svg(records: Sequence[Mapping[str, Any]]) -> Markup:
    """An SVG scatter of efficiency score against parameters (M), one point per run, coloured by config."""
    configs, shown = configs_of(records)  # the same order, hence colours, as the γ plots
    pts = [r for r in records if r.get("params_m") is not None and r.get("eff_score") is not None]
    name, title = "efficiency", "Efficiency score against parameters"
    with _style(name):
        if not pts:
            return _empty(name, title, "no runs with params_m and iou_100")
        fig = Figure(figsize=(1.3 * WIDTH_IN, 3.4 + 0.18 * len(configs)), layout="constrained")
        ax = fig.add_subplot()
        for i, c in enumerate(configs):
            mine = [r for r in pts if config_key(r, shown) == c]
            if not mine:
                continue
            drawn = ax.scatter(
                [r["params_m"] for r in mine],
                [r["eff_score"] for r in mine],
                s=30,
                color=colour(i),
                edgecolors="white",
                linewidths=0.8,
                label=_plain(config_label(c)),
                zorder=3,
            )
            drawn.set_gid(f"{name}-s{i}")
        # Anchored at zero: the score and the parameter count are ratios, their origin is meaningful.
        ax.set_xlim(left=0.0)
        ax.set_ylim(bottom=0.0)
        ax.set(title=title, xlabel="parameters (M)", ylabel="100 · IoU_100 / params (M)")
        fig.legend(loc="outside lower center")
        return _svg(fig, name, title)

"""IoU-per-range report: finished runs (``metrics.json``) and Optuna trials → one self-contained HTML page.

The page holds the focal-loss γ sweep per sampler × backbone (the paper's Table II: IoU_100/50/20 against γ, as
line plots with 95 % interval error bars and a table, mean ± std and the Student-t 95 % interval over seeds), the
records' val and test sections side by side per grid point, the efficiency score against parameters (Table III), the best
runs by IoU_100, sample BEV pictures and the files that were skipped. It works offline: inline CSS, Matplotlib
figures as inline SVG, a few lines of inline script, pictures as base64 PNG data URIs.

    python -m bev360.report logs/ --study gamma --out reports/index.html

Modules: ``records`` collects runs (through ``bev360.record``, the one reader of ``metrics.json``) and Optuna
trials; ``tables`` aggregates them into Table II/III; ``plots`` draws the figures; ``page`` renders the Jinja2
templates in ``templates/``; ``__main__`` is the command line.

Why Matplotlib SVG rather than Plotly: on the test fixtures (20 runs, 4 trials, 3 pictures) the page is 120 kB
with the four figures as Matplotlib SVG (92 kB of it), and 4.9 MB with the same figures in Plotly, 4.8 MB of
which is plotly.js inlined to keep the page one offline file (Matplotlib 3.11, Plotly 7.2). Plotly's hover
adds little here: every plotted value is also in the tables below the plots.
"""

from bev360.report.page import (
    PICTURE_MAX_SIDE,
    gamma_plots_html,
    gamma_table_html,
    render_html,
    stages_table_html,
)
from bev360.report.plots import efficiency_plot_svg, gamma_plot_svg
from bev360.report.records import (
    IOU_KEYS,
    ReportWarning,
    collect_runs,
    collect_studies,
    collect_trials,
    efficiency,
    read_metrics,
    redact,
    storage_url,
    unique_records,
)
from bev360.report.tables import (
    CONFIDENCE,
    CONFIG_FIELDS,
    RANGE_LABELS,
    STAGE_SECTIONS,
    Cell,
    GammaTable,
    best_runs,
    efficiency_table,
    gamma_table,
    row_label,
)

__all__ = [
    "CONFIDENCE",
    "CONFIG_FIELDS",
    "IOU_KEYS",
    "PICTURE_MAX_SIDE",
    "RANGE_LABELS",
    "STAGE_SECTIONS",
    "Cell",
    "GammaTable",
    "ReportWarning",
    "best_runs",
    "collect_runs",
    "collect_studies",
    "collect_trials",
    "efficiency",
    "efficiency_plot_svg",
    "efficiency_table",
    "gamma_plot_svg",
    "gamma_plots_html",
    "gamma_table",
    "gamma_table_html",
    "read_metrics",
    "redact",
    "render_html",
    "row_label",
    "stages_table_html",
    "storage_url",
    "unique_records",
]

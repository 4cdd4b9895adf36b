"""Line plots as PNG: the training curves of `reflow6d train` and the learning curves of bench/accuracy.py.

matplotlib's Agg canvas on a bare Figure (imported inside the functions, no pyplot state, no display needed);
files are written atomically (matting_render.io.atomic_target). No torch.
"""
from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from matting_render.io import atomic_target

THICK = ("total", "rot_err_deg")         # log.csv columns drawn thicker
NOT_PLOTTED = ("iteration", "lr", "time_s")


@dataclass
class Series:
    """One line, y against x. Missing values (None, "", NaN; on a log axis also <= 0) leave a gap."""
    label: str
    x: Sequence[float]
    y: Sequence
    color: int | None = None     # index into matplotlib's colour cycle (None: the series' position in the list)
    dashed: bool = False
    width: float = 1.0
    markers: bool = False


def _value(v, log_y: bool) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return math.nan
    return f if math.isfinite(f) and (f > 0 or not log_y) else math.nan


def line_plot(png_path, series: Sequence[Series], *, xlabel: str = "iteration", ylabel: str = "",
              log_y: bool = False, x_range=None, y_range=None, title: str = "",
              size: tuple[float, float] = (10.0, 5.2), dpi: int = 100) -> None:
    """Draw `series` into one axes (legend on the right) and write it to `png_path`. x_range / y_range:
    (lo, hi) limits, either may be None (automatic)."""
    from matplotlib import rcParams
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    colors = rcParams["axes.prop_cycle"].by_key()["color"]
    any_value = False
    for i, s in enumerate(series):
        y = [_value(v, log_y) for v in s.y]
        any_value |= any(not math.isnan(v) for v in y)
        ax.plot([float(x) for x in s.x], y, label=s.label, linewidth=s.width, linestyle="--" if s.dashed else "-",
                color=colors[(i if s.color is None else s.color) % len(colors)],
                marker="o" if s.markers else None, markersize=3)
    if log_y and any_value:      # a log axis without a positive value would only warn
        ax.set_yscale("log")
    if x_range is not None:
        ax.set_xlim(*x_range)
    if y_range is not None:
        ax.set_ylim(*y_range)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.grid(True, color="0.9")
    if series:
        ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize="small", frameon=False)
    with atomic_target(png_path) as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")


def plot_training_log(csv_path, png_path) -> bool:
    """log.csv of `reflow6d train` -> its loss terms and rotation error against iteration (log y), one line per
    column. Returns False (and writes nothing) when the log has no rows."""
    with open(Path(csv_path), newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return False
    its = [float(r["iteration"]) for r in rows]
    series = [Series(k, its, [r.get(k) for r in rows], width=2.0 if k in THICK else 1.0)
              for k in rows[0] if k not in NOT_PLOTTED and not k.startswith("gshare_")]
    line_plot(png_path, series, ylabel="loss terms, rotation error (deg)", log_y=True)
    return True

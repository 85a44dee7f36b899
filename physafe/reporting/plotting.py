"""Shared figure helpers: print size, the black-and-white styles and atomic PNG+PDF saving.

Figures are drawn at the size they are printed (a paper's single column is ~3.5 in wide, a
double column ~7 in), so that a font given in points is that size on paper; no text is
smaller than ``MIN_FONT_PT``. ``tests/test_figures.py`` checks every figure of the report.
"""

from __future__ import annotations

import functools
from pathlib import Path

SINGLE_COLUMN_IN = 3.5
DOUBLE_COLUMN_IN = 7.0
MIN_FONT_PT = 8.0
PRINT_RC = {  # every text at >= MIN_FONT_PT on paper
    "font.size": 8, "axes.titlesize": 8, "axes.labelsize": 8, "xtick.labelsize": 8,
    "ytick.labelsize": 8, "legend.fontsize": 8, "figure.titlesize": 9,
    "lines.linewidth": 1.0, "lines.markersize": 4.5, "axes.linewidth": 0.6,
    "legend.frameon": False,
}


def print_style(draw):
    """Decorator: run a figure function under ``PRINT_RC`` (restored afterwards)."""

    @functools.wraps(draw)
    def wrapper(*args, **kwargs):
        import matplotlib

        with matplotlib.rc_context(PRINT_RC):
            return draw(*args, **kwargs)

    return wrapper

STYLES = [  # black-and-white readable: line style + marker + grey level per configuration
    {"ls": "-", "marker": "o", "color": "0.0"},
    {"ls": "--", "marker": "s", "color": "0.35"},
    {"ls": ":", "marker": "^", "color": "0.4"},
    {"ls": "-.", "marker": "D", "color": "0.2"},
    {"ls": (0, (5, 1, 1, 1, 1, 1)), "marker": "v", "color": "0.45"},
]


def save_figure(fig, out: Path, stem: str) -> list[str]:
    """``out/stem.png`` and ``.pdf``, each written to a temporary name and moved in place;
    returns the file names."""
    paths = []
    for ext in ("png", "pdf"):
        path = out / f"{stem}.{ext}"
        tmp = out / f".{stem}.tmp.{ext}"
        # tight: crop to the drawn content; a small pad (not 0.1 in) keeps the print width
        fig.savefig(tmp, dpi=200 if ext == "png" else None, bbox_inches="tight",
                    pad_inches=0.01)
        tmp.replace(path)
        paths.append(path.name)
    return paths

"""Shared figure helpers: the black-and-white styles and atomic PNG+PDF saving."""

from __future__ import annotations

from pathlib import Path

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
        fig.savefig(tmp, dpi=200 if ext == "png" else None, bbox_inches="tight")
        tmp.replace(path)
        paths.append(path.name)
    return paths

"""A photo-like preview of a plot: strokes coloured by drawing order, pen-up moves faint."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from daemon.plot.document import Document
from daemon.plot.profiles import Profile


def render_preview(
    placed: Document, profile: Profile, out: Path, home: np.ndarray, title: str = ""
) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    w, h = profile.box
    aspect = h / w
    fig, ax = plt.subplots(figsize=(6, max(2.5, 6 * aspect)), dpi=130)
    ax.add_patch(plt.Rectangle((0, 0), w, h, fill=True, fc="#fbfaf5", ec="#999999", lw=0.8))
    strokes = list(placed.strokes())
    n = max(len(strokes), 1)
    colours = plt.get_cmap("viridis")(np.linspace(0, 0.9, n))
    ax.add_collection(LineCollection(strokes, colors=colours, linewidths=1.0, capstyle="round"))
    # Pen-up legs, home legs included, drawn faint and dashed.
    legs, pos = [], home
    for layer in placed.layers:
        pos = home
        for s in layer.strokes:
            legs.append(np.array([pos, s[0]]))
            pos = s[-1]
        if layer.strokes:
            legs.append(np.array([pos, home]))
    ax.add_collection(
        LineCollection(legs, colors="#d62728", linewidths=0.5, alpha=0.35, linestyles=(0, (2, 2)))
    )
    ax.plot(*home, marker="s", color="#d62728", ms=4)
    ax.set_xlim(-0.03 * w, 1.03 * w)
    ax.set_ylim(1.03 * h, -0.03 * h)  # page coordinates: y down
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    for side in ax.spines.values():
        side.set_visible(False)
    ax.set_title(
        title or f"{profile.name}: {len(strokes)} strokes, order dark -> light, pen-up dashed",
        fontsize=8,
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, bbox_inches="tight")
    plt.close(fig)
    return out

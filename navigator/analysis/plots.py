"""Figures of the tracking error (matplotlib, Agg; files only)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from navigator.analysis.tracking_error import PAPER_MAX_ERROR_MM, RecordingAnalysis

PRIMITIVE_MARKERS = {"glide": "o", "rebound": "s", "launch": "^"}
PRIMITIVE_COLORS = {"start": "#444444", "glide": "#1f77b4", "rebound": "#ff7f0e",
                    "launch": "#2ca02c"}


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _label(a: RecordingAnalysis) -> str:
    bits = [b for b in (a.anatomy, a.target) if b]
    return f"{a.name}" + (f" ({' '.join(bits)})" if bits else "")


def plot_tracking_error(analyses: Sequence[RecordingAnalysis], path: str | Path) -> Path:
    """Like the paper's tracking-error figure: per-node error (mm) per recording, and the
    distribution per recording and pooled, against the paper's 0.64 mm maximum."""
    plt = _plt()
    path = Path(path)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.5), gridspec_kw={"width_ratios": [3, 2]})
    for a in analyses:
        e = a.errors()
        x = np.arange(1, len(e) + 1)
        line, = ax1.plot(x, e, "-", lw=1, alpha=0.8, label=_label(a))
        for prim, mk in PRIMITIVE_MARKERS.items():
            sel = [j for j, n in enumerate(a.nodes) if n.primitive == prim]
            if sel:
                ax1.plot(x[sel], e[sel], mk, color=line.get_color(), ms=5, ls="none")
        near = a.errors("nearest_error_mm")
        if a.mode == "step" and np.isfinite(near).any():
            ax1.plot(x, near, "--", color=line.get_color(), lw=0.8)
        t = a.errors("true_error_3d_mm")
        if np.isfinite(t).any():
            ax1.plot(x, t, ":", color=line.get_color(), lw=1)
    for prim, mk in PRIMITIVE_MARKERS.items():
        ax1.plot([], [], mk, color="grey", ls="none", label=prim)
    ax1.axhline(PAPER_MAX_ERROR_MM, color="k", ls="--", lw=1, label="paper max 0.64 mm")
    ax1.set_xlabel("plan node (in order reached)")
    ax1.set_ylabel("tracking error [mm at isocentre]")
    ax1.set_title("Tracking error per plan node (markers: primitive; dashed: nearest frame; "
                  "dotted: true 3D)", fontsize=10)
    ax1.legend(fontsize=7, loc="upper left", ncol=2)
    ax1.set_ylim(0, max(ax1.get_ylim()[1], 1.3 * PAPER_MAX_ERROR_MM))
    data = [a.errors()[np.isfinite(a.errors())] for a in analyses]
    labels = [a.name for a in analyses]
    if len(analyses) > 1:
        data.append(np.concatenate(data) if data else np.array([]))
        labels.append("pooled")
    data = [d if len(d) else np.array([np.nan]) for d in data]
    ax2.boxplot(data, showfliers=True)
    ax2.set_xticks(range(1, len(labels) + 1), labels, rotation=30, ha="right", fontsize=7)
    ax2.axhline(PAPER_MAX_ERROR_MM, color="k", ls="--", lw=1)
    ax2.set_ylabel("tracking error [mm]")
    ax2.set_title("Distribution")
    ax2.set_ylim(0, max(ax2.get_ylim()[1], 1.1 * PAPER_MAX_ERROR_MM))
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_overlay(a: RecordingAnalysis, image: np.ndarray | None, wires: dict,
                 path: str | Path) -> Path:
    """The projected plan nodes (coloured by primitive) and the observed wire at each
    node's frame, over a frame of the recording."""
    plt = _plt()
    path = Path(path)
    fig, ax = plt.subplots(figsize=(6, 6))
    if image is not None:
        ax.imshow(image if image.ndim == 2 else image[..., ::-1], cmap="gray")
    for n in a.nodes:
        w = wires.get(n.frame)
        if w is not None and w[0] is not None:
            ax.plot(w[0][:, 0], w[0][:, 1], "-", color="#d62728", lw=0.8, alpha=0.5)
    px = np.array([n.node_px for n in a.nodes]).reshape(-1, 2)
    if len(px):
        ax.plot(px[:, 0], px[:, 1], "-", color="w", lw=0.8, alpha=0.8)
        ax.scatter(px[:, 0], px[:, 1], s=22, edgecolors="k", linewidths=0.5,
                   c=[PRIMITIVE_COLORS.get(n.primitive, "#9467bd") for n in a.nodes], zorder=3)
    if image is not None:
        ax.set_xlim(0, image.shape[1])
        ax.set_ylim(image.shape[0], 0)
    else:
        ax.set_aspect("equal")
        ax.invert_yaxis()
    ax.set_title(f"{_label(a)}: plan (dots) vs observed wire (red)", fontsize=8)
    ax.set_axis_off()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

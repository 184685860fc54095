"""Figures of the mixture of experts: expert usage per terrain, expert similarity, and the
router weights along a course. Each plotting function saves a PNG (dpi 120) and returns the
figure, already closed in pyplot so that many can be drawn in a loop."""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")

import matplotlib.pyplot as plt
from matplotlib.axes import Axes
from matplotlib.figure import Figure

DPI = 120
EPS = 1e-8
SEGMENT_SHADES = ("#e8eef7", "#f7f2e6")  # alternating light backgrounds of course segments


def expert_labels(num_experts: int) -> list[str]:
    """Expert tick labels E1..EN."""
    return [f"E{i + 1}" for i in range(num_experts)]


def _save(fig: Figure, path: Path) -> Figure:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    return fig


def _annotated_heatmap(
    ax: Axes, values: np.ndarray, vmin: float, vmax: float, cmap: str, cbar_label: str
) -> None:
    """imshow with a colorbar and each cell's value (2 decimals, "–" for NaN) written in it."""
    image = ax.imshow(values, cmap=cmap, vmin=vmin, vmax=vmax, aspect="auto")
    cbar = ax.figure.colorbar(image, ax=ax)
    cbar.set_label(cbar_label)
    mid = 0.5 * (vmin + vmax)
    dark_high = cmap == "viridis"  # viridis is light at the top; coolwarm is light mid-range
    for (row, col), value in np.ndenumerate(values):
        if np.isnan(value):
            text, color = "–", "black"
        else:
            text = f"{value:.2f}"
            if dark_high:
                color = "black" if value > mid else "white"
            else:
                color = "white" if abs(value - mid) > 0.6 * (vmax - mid) else "black"
        ax.text(col, row, text, ha="center", va="center", color=color, fontsize=9)


def expert_usage_heatmap(
    usage: np.ndarray,
    terrains: list[str],
    path: Path,
    title: str = "Expert usage per terrain",
) -> Figure:
    """Heatmap of usage [num_terrains, num_experts], the mean router weight (0-1, rows sum to
    1) of each expert on each terrain: terrains on y, experts E1..EN on x. Saved to path."""
    usage = np.asarray(usage, dtype=float)
    if usage.ndim != 2:
        raise ValueError(f"usage must be [num_terrains, num_experts], got shape {usage.shape}")
    if usage.shape[0] != len(terrains):
        raise ValueError(f"usage has {usage.shape[0]} rows but {len(terrains)} terrains were given")
    rows, experts = usage.shape
    fig, ax = plt.subplots(figsize=(1.0 + 0.8 * experts, 1.2 + 0.5 * rows))
    _annotated_heatmap(ax, usage, 0.0, 1.0, "viridis", "mean router weight")
    ax.set_xticks(range(experts), expert_labels(experts))
    ax.set_yticks(range(rows), list(terrains))
    ax.set_xlabel("expert")
    ax.set_ylabel("terrain")
    ax.set_title(title)
    return _save(fig, path)


def expert_similarity_heatmap(
    similarity: np.ndarray,
    path: Path,
    title: str = "Cosine similarity between expert actions",
) -> Figure:
    """Heatmap of similarity [E, E], the pairwise cosine similarity (-1..1) between the
    experts' actions, experts E1..EN on both axes. Saved to path."""
    similarity = np.asarray(similarity, dtype=float)
    if similarity.ndim != 2 or similarity.shape[0] != similarity.shape[1]:
        raise ValueError(f"similarity must be a square [E, E] matrix, got {similarity.shape}")
    experts = similarity.shape[0]
    size = 1.5 + 0.7 * experts
    fig, ax = plt.subplots(figsize=(size + 1.0, size))
    _annotated_heatmap(ax, similarity, -1.0, 1.0, "coolwarm", "cosine similarity")
    labels = expert_labels(experts)
    ax.set_xticks(range(experts), labels)
    ax.set_yticks(range(experts), labels)
    ax.set_title(title)
    return _save(fig, path)


def router_along_course(
    distance: np.ndarray,
    weights: np.ndarray,
    segments: list[tuple[float, float, str]],
    path: Path,
    title: str = "Router weights along the course",
) -> Figure:
    """Router weights [T, E] against distance [T] (m) along a course, one line per expert,
    over the course's segments (start_m, end_m, terrain label) shaded in turn. Saved to path."""
    distance = np.asarray(distance, dtype=float)
    weights = np.asarray(weights, dtype=float)
    if distance.ndim != 1:
        raise ValueError(f"distance must be [T], got shape {distance.shape}")
    if weights.ndim != 2 or weights.shape[0] != distance.shape[0]:
        raise ValueError(
            f"weights must be [T, E] with T = {distance.shape[0]} (distance), "
            f"got shape {weights.shape}"
        )
    for start, end, label in segments:
        if end < start:
            raise ValueError(f"segment {label!r} ends ({end} m) before it starts ({start} m)")
    fig, ax = plt.subplots(figsize=(10.0, 4.0))
    for i, (start, end, label) in enumerate(segments):
        ax.axvspan(start, end, color=SEGMENT_SHADES[i % len(SEGMENT_SHADES)], zorder=0, lw=0)
        ax.text(
            0.5 * (start + end),
            1.01,
            label,
            transform=ax.get_xaxis_transform(),
            ha="center",
            va="bottom",
            fontsize=9,
        )
    for e, label in enumerate(expert_labels(weights.shape[1])):
        ax.plot(distance, weights[:, e], label=label, lw=1.5, zorder=2)
    ax.set_xlabel("distance along the course (m)")
    ax.set_ylabel("router weight")
    ax.set_ylim(0.0, 1.0)
    # the whole course, however far the robot got (labels outside the axis would also
    # stretch the saved picture)
    ends = [float(x) for a, b, _ in segments for x in (a, b)] + distance.tolist()
    if ends:
        ax.set_xlim(min(ends), max(ends))
    ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False)
    ax.set_title(title, pad=20)
    return _save(fig, path)


def expert_cosine_similarity(expert_actions: np.ndarray) -> np.ndarray:
    """expert_actions [S, E, A] (samples, experts, action dims) -> [E, E], the mean over the
    samples of the cosine similarity between the experts' action vectors (a zero vector has
    similarity 0 with every expert)."""
    actions = np.asarray(expert_actions, dtype=float)
    if actions.ndim != 3:
        raise ValueError(f"expert_actions must be [S, E, A], got shape {actions.shape}")
    if actions.shape[0] == 0:
        raise ValueError("expert_actions has no samples")
    norms = np.linalg.norm(actions, axis=-1, keepdims=True)
    unit = actions / np.maximum(norms, EPS)
    return np.einsum("sea,sfa->ef", unit, unit) / actions.shape[0]

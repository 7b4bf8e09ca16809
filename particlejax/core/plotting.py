"""Pictures of particle states (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def particles_png(path, position, radius, velocity=None, title: str = "") -> Path:
    """Particles coloured by speed: discs drawn to scale in 2D, a scatter in 3D."""
    plt = _pyplot()
    position = np.asarray(position, float)
    radius = np.broadcast_to(np.asarray(radius, float), position.shape[:1])
    speed = np.zeros(len(position)) if velocity is None else np.linalg.norm(np.asarray(velocity, float), axis=1)
    dim = position.shape[1]
    fig = plt.figure(figsize=(6, 6))
    if dim == 2:
        from matplotlib.collections import PatchCollection
        from matplotlib.patches import Circle

        ax = fig.add_subplot(111)
        patches = PatchCollection([Circle(p, r) for p, r in zip(position, radius)], cmap="viridis")
        patches.set_array(speed)
        ax.add_collection(patches)
        lo = (position - radius[:, None]).min(0)
        hi = (position + radius[:, None]).max(0)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        mappable = patches
    else:
        ax = fig.add_subplot(111, projection="3d")
        span = max(float((position.max(0) - position.min(0)).max()) / 2, float(radius.max()))
        # marker area in points^2: roughly to scale for a 6-inch figure
        mappable = ax.scatter(position[:, 0], position[:, 1], position[:, 2], c=speed, cmap="viridis",
                              s=(radius / span * 180.0) ** 2, depthshade=True, edgecolors="none")
        centre = (position.max(0) + position.min(0)) / 2
        ax.set_xlim(centre[0] - span, centre[0] + span)
        ax.set_ylim(centre[1] - span, centre[1] + span)
        ax.set_zlim(position[:, 2].min(), position[:, 2].min() + 2 * span)
        ax.set_zlabel("z")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    fig.colorbar(mappable, ax=ax, shrink=0.7, label="speed")
    if title:
        ax.set_title(title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path

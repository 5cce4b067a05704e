"""Preview pictures of a generated motion against its ground truth (for the tracker's artifacts).

Two views of a few evenly spaced frames' skeletons, in the sequence's canonical frame (start at
the origin facing -Z): from the side (z, y) and from above (x, z); ground truth in blue, the
generated motion in orange, the goal as a star. matplotlib (Agg, no display) is imported inside.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from circle_core.atomic import atomic_path
from circle_core.skeleton import SMPLX_PARENTS


def motion_preview(gt_joints: np.ndarray, gen_joints: np.ndarray, goal: np.ndarray, path: str | Path,
                   title: str = "", n_poses: int = 5) -> Path:
    """Draw the preview and write it as PNG.

    Args:
        gt_joints: (T, 22, 3) metres, ground truth; gen_joints: (T', 22, 3) metres, generated.
        goal: (3,) metres, the goal wrist position, same frame.
        path: the .png to write (atomically).
        n_poses: frames drawn per motion, evenly spaced from first to last.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    bones = [(p, j) for j, p in enumerate(SMPLX_PARENTS) if p >= 0]
    fig, axes = plt.subplots(1, 2, figsize=(9, 4.5), dpi=100)
    views = (("side (z, y)", 2, 1), ("top (x, z)", 0, 2))
    for ax, (name, a, b) in zip(axes, views):
        for joints, colour, label in ((gt_joints, "tab:blue", "ground truth"),
                                      (gen_joints, "tab:orange", "generated")):
            frames = np.unique(np.linspace(0, len(joints) - 1, n_poses).round().astype(int))
            for k, t in enumerate(frames):
                segs = [[(joints[t, p, a], joints[t, p, b]), (joints[t, j, a], joints[t, j, b])]
                        for p, j in bones]
                ax.add_collection(LineCollection(segs, colors=colour, linewidths=1.2,
                                                 alpha=0.25 + 0.75 * (k + 1) / len(frames),
                                                 label=label if k == len(frames) - 1 else None))
            ax.plot(joints[:, 0, a], joints[:, 0, b], color=colour, linestyle=":", linewidth=1)
        ax.scatter([goal[a]], [goal[b]], marker="*", s=120, color="tab:red", zorder=5)
        ax.set_title(name)
        ax.autoscale()
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path


__all__ = ["motion_preview"]

"""Bird's-eye views of scenes: lanes, agents with their future boxes, the ground truth and the plans.

Axes are the ego frame drawn with the driver's left up: x (forward) to the right, −y up
(DESIGN §3: +y is the driver's right). Every pose is a vehicle-centre pose.

``plans``: name -> ``(T, 3)`` plan of this scene; ``samples``: ``(G, T, 3)`` drawn faint.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from coworld_rl.plots.style import COLORS, plt, save
from coworld_rl.types import SCENARIO_FAMILIES, Scene

PLAN_COLORS = {"ground truth": "black", "w/o RL": COLORS[0], "w/ RL": COLORS[3]}


def _box(x: float, y: float, psi: float, length: float, width: float) -> np.ndarray:
    """(5, 2) closed corner ring of a box, in plot coordinates (x, −y)."""
    c, s = np.cos(psi), np.sin(psi)
    half = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1], [1, 1]]) * [length / 2, width / 2]
    pts = half @ np.array([[c, s], [-s, c]]) + [x, y]
    return pts * [1, -1]


def _lane_polygon(line: np.ndarray, widths: np.ndarray) -> np.ndarray | None:
    if len(line) < 2:
        return None
    d = np.gradient(line, axis=0)
    n = np.stack([-d[:, 1], d[:, 0]], 1) / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-6)
    left, right = line + n * widths[:, None] / 2, line - n * widths[:, None] / 2
    return np.concatenate([left, right[::-1]]) * [1, -1]


def draw_scene(
    ax,
    scene: Scene,
    plans: Mapping[str, np.ndarray] | None = None,
    samples: np.ndarray | None = None,
    scores: Mapping[str, float] | None = None,
    future_every: int = 10,
) -> None:
    """Draw one scene on ``ax`` (lanes, agents now and every ``future_every`` states, ego, plans; PDMS in the title)."""
    for lane, valid, w, on_route in zip(scene.lanes, scene.lanes_valid, scene.lane_widths, scene.lane_on_route):
        poly = _lane_polygon(lane[valid], w[valid])
        if poly is not None:
            ax.fill(poly[:, 0], poly[:, 1], color="#e4e4e4" if not on_route else "#d2d9e6", lw=0, zorder=0)
            ax.plot(lane[valid, 0], -lane[valid, 1], color="white", lw=0.6, ls="--", zorder=1)
    agents, valid = scene.agents, scene.agents_valid
    for n in range(agents.shape[1]):
        for s in range(future_every, agents.shape[0], future_every):
            if valid[s, n]:
                ring = _box(*agents[s, n])
                ax.plot(
                    ring[:, 0], ring[:, 1], color=COLORS[1], lw=0.6, alpha=0.25 + 0.15 * (s // future_every), zorder=2
                )
        if valid[0, n]:
            ring = _box(*agents[0, n])
            ax.fill(ring[:, 0], ring[:, 1], color=COLORS[1], alpha=0.85, zorder=3)
    ego = _box(0.0, 0.0, 0.0, *scene.ego_size)
    ax.fill(ego[:, 0], ego[:, 1], color="#333333", zorder=4)
    if samples is not None:
        for traj in samples:
            ax.plot(traj[:, 0], -traj[:, 1], color=PLAN_COLORS["w/ RL"], lw=0.7, alpha=0.18, zorder=5)
    all_plans = {"ground truth": scene.future, **(plans or {})}
    for i, (name, traj) in enumerate(all_plans.items()):
        traj = np.concatenate([[[0.0, 0.0, 0.0]], np.asarray(traj)])
        ax.plot(
            traj[:, 0],
            -traj[:, 1],
            marker="o",
            ms=2.5,
            lw=1.6 if name != "ground truth" else 2.2,
            ls="-" if name != "ground truth" else ":",
            color=PLAN_COLORS.get(name, COLORS[(i + 4) % len(COLORS)]),
            label=name,
            zorder=6,
        )
    pts = np.concatenate([np.asarray(t)[:, :2] for t in all_plans.values()] + [np.zeros((1, 2))])
    x0, x1 = pts[:, 0].min() - 12, pts[:, 0].max() + 12
    yc, half = pts[:, 1].mean(), max(np.ptp(pts[:, 1]) / 2 + 8, 0.3 * (x1 - x0))  # a readable, not a sliver, panel
    ax.set_xlim(x0, x1)
    ax.set_ylim(-(yc + half), -(yc - half))
    ax.set_aspect("equal")
    ax.grid(False)
    ax.tick_params(labelsize=6)
    sc = " · ".join(f"{k} {100 * v:.0f}" for k, v in (scores or {}).items())
    ax.set_title(
        f"{scene.scenario}/{scene.variant}  {scene.scene_id.split('-', 2)[-1]}" + (f"\nPDMS: {sc}" if sc else ""),
        fontsize=7,
    )


def bev_grid(
    scenes: Sequence[Scene],
    path: Path | str,
    plans: Mapping[str, np.ndarray] | None = None,
    samples: np.ndarray | None = None,
    scores: Mapping[str, np.ndarray] | None = None,
    cols: int = 4,
    title: str = "",
) -> Path:
    """A grid of :func:`draw_scene` panels. ``plans[name]`` is ``(B, T, 3)``, ``samples`` ``(B, G, T, 3)``,
    ``scores[name]`` ``(B,)`` PDMS (shown in the legend)."""
    b = len(scenes)
    cols = min(cols, b)
    rows = -(-b // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.0 * cols, 3.4 * rows), squeeze=False)
    for i, ax in enumerate(axes.flat):
        if i >= b:
            ax.axis("off")
            continue
        draw_scene(
            ax,
            scenes[i],
            {k: v[i] for k, v in (plans or {}).items()},
            None if samples is None else samples[i],
            {k: float(v[i]) for k, v in (scores or {}).items()},
        )
    handles, labels = axes.flat[0].get_legend_handles_labels()
    if samples is not None:
        handles.append(plt.Line2D([], [], color=PLAN_COLORS["w/ RL"], alpha=0.3, lw=0.8))
        labels.append(f"w/ RL samples (G={samples.shape[1]})")
    handles += [plt.Rectangle((0, 0), 1, 1, color=COLORS[1]), plt.Rectangle((0, 0), 1, 1, fill=False, ec=COLORS[1])]
    labels += ["agents at t0", "agents at +1..4 s"]
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=7, frameon=False)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    return save(fig, path)


def pick_scenes(scenes: Sequence[Scene], per_family: int = 2) -> list[Scene]:
    """The first ``per_family`` scenes of every scenario family, in family order."""
    out = []
    for fam in SCENARIO_FAMILIES:
        out += [s for s in scenes if s.scenario == fam][:per_family]
    return out

"""A picture of the world: a top view of one layout and the four views of the same moment."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib import patches  # noqa: E402

from dronekt.pipeline.sim.env import DroneEnv  # noqa: E402
from dronekt.pipeline.sim.views import depth_u8  # noqa: E402
from dronekt.pipeline.sim.world import DISTRACTOR_RGBA, PARTITION_RGBA, PILLAR_RGBA, TARGET_RGBA  # noqa: E402


def world_figure(out: str | Path, config="default", seed: int = 13, steps: int = 3):
    env = DroneEnv(view="nav", config=config, extra_views=("rgb", "depth", "rgbd", "depth_mm"))
    obs, info = env.reset(seed=seed)
    for _ in range(steps):
        obs, *_, info = env.step(0)
    cfg, lay = env.cfg, env.world.layout
    fig = plt.figure(figsize=(12, 5.2), dpi=150)
    grid = fig.add_gridspec(2, 4, width_ratios=[2.2, 1, 1, 1.2])
    ax = fig.add_subplot(grid[:, 0])
    half = cfg.room_size / 2
    ax.add_patch(patches.Rectangle((-half, -half), cfg.room_size, cfg.room_size, fill=False, linewidth=3))
    s = cfg.target_size
    ax.add_patch(patches.Rectangle(lay.target - s / 2, s, s, color=TARGET_RGBA[:3], label="target"))
    for i, xy in enumerate(lay.distractors):
        ax.add_patch(patches.Rectangle(xy - s / 2, s, s, color=DISTRACTOR_RGBA[i % len(DISTRACTOR_RGBA)][:3],
                                       label=None if i else "distractor boxes (floor to ceiling)"))
    for i, xy in enumerate(lay.pillars):
        ax.add_patch(patches.Circle(xy, cfg.pillar_radius, color=PILLAR_RGBA[:3], label=None if i else "pillars"))
    for x, y, yaw in lay.partitions:
        dx, dy = cfg.partition_length / 2 * math.cos(yaw), cfg.partition_length / 2 * math.sin(yaw)
        ax.plot([x - dx, x + dx], [y - dy, y + dy], color=PARTITION_RGBA[:3], linewidth=4)
    pos, yaw = env.pose()[0], env.yaw()
    ax.plot(*lay.start, "kx", label="start")
    ax.add_patch(patches.Circle(pos[:2], 0.15, color="black", label=f"drone, after {steps} steps forward"))
    h = math.radians(cfg.fov_deg) * 4 / 3 / 2  # about half the horizontal field of view
    for k, a in enumerate((yaw - h, yaw + h)):
        ax.plot([pos[0], pos[0] + 2 * math.cos(a)], [pos[1], pos[1] + 2 * math.sin(a)], "k:", linewidth=1,
                label=None if k else "camera's field of view")
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2, frameon=False)
    ax.set_xlim(-half - 0.3, half + 0.3)
    ax.set_ylim(-half - 0.3, half + 0.3)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"top view (world seed {seed}): the red target", fontsize=9)
    v = info["views"]
    panels = [("rgb (84x84x3)", v["rgb"], None), ("depth (84x84x1)", v["depth"][..., 0], "gray"),
              ("rgbd: its depth channel", v["rgbd"][..., 3], "gray"),
              ("nav: 16x12 depth grid", (obs[:192].reshape(12, 16) * 255), "gray")]
    for k, (title, img, cmap) in enumerate(panels):
        a = fig.add_subplot(grid[k // 2, 1 + k % 2])
        shown = a.imshow(img, cmap=cmap, vmin=0, vmax=255)
        a.set_title(title, fontsize=8)
        a.axis("off")
        if k == 1:  # the depth images' scale: uint8 0-255 is 0 to depth_range metres
            bar = fig.colorbar(shown, ax=a, fraction=0.046, pad=0.04, ticks=[0, 127.5, 255])
            bar.ax.set_yticklabels(["0 m", f"{cfg.depth_range / 2:g} m", f"{cfg.depth_range:g} m"], fontsize=7)
    a = fig.add_subplot(grid[:, 3])
    a.axis("off")
    diagonal = math.sqrt(2) * cfg.room_size
    a.text(0, 0.5, "nav view, after the depth grid:\n"
                   f"distance to the target\n{obs[192]:.3f} x room diagonal\n= {obs[192] * diagonal:.2f} m\n"
                   f"bearing {obs[193]:.3f} x pi\n= {int(round(math.degrees(obs[193] * math.pi)))} deg (left +)\n\n"
                   f"depth at the image centre\n{v['depth_mm'][42, 42] / 1000:.2f} m "
                   f"(uint8 {depth_u8(v['depth_mm'], cfg.far_mm)[42, 42, 0]} of 255 = {cfg.depth_range:g} m)",
           fontsize=8)
    fig.tight_layout()
    fig.savefig(out, bbox_inches="tight")  # the legend below the top view
    plt.close(fig)
    env.close()
    return out


"""Draw docs/img/dataflow.png: the data flow from a robot's camera to its merged map.

Run from the repository root: ``python docs/img/make_dataflow.py`` (matplotlib, Agg backend).
The figure is described in docs/architecture.md; redraw it when a key or a process changes.
"""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch  # noqa: E402

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "dataflow.png")

PROCESS = "#eef3fb"     # a process (its own OS process, its own Zenoh session)
CORE = "#ffffff"        # a pure core module inside a process
SHELL = "#fff4dc"       # the Zenoh shell of a process
EDGE = "#34495e"


def box(ax, x, y, w, h, title, body="", face=CORE, title_size=11, body_size=9, dashed=False):
    ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0.3,rounding_size=0.8",
                                facecolor=face, edgecolor=EDGE, linewidth=1.4,
                                linestyle="--" if dashed else "-"))
    ax.text(x + w / 2, y + h - 1.2, title, ha="center", va="top", fontsize=title_size, weight="bold")
    if body:
        ax.text(x + w / 2, y + h - 3.6, body, ha="center", va="top", fontsize=body_size, linespacing=1.35)


def arrow(ax, p, q, label="", color=EDGE, rad=0.0, style="-|>", lw=1.5, label_xy=None, size=8.5,
          ls="-", ha="center"):
    ax.add_patch(FancyArrowPatch(p, q, arrowstyle=style, mutation_scale=14, color=color, linewidth=lw,
                                 connectionstyle=f"arc3,rad={rad}", linestyle=ls))
    if label:
        lx, ly = label_xy if label_xy else ((p[0] + q[0]) / 2, (p[1] + q[1]) / 2)
        ax.text(lx, ly, label, ha=ha, va="center", fontsize=size, color=color,
                bbox=dict(boxstyle="round,pad=0.2", facecolor="white", edgecolor="none", alpha=0.9))


def main() -> None:
    fig, ax = plt.subplots(figsize=(18, 10.6), dpi=100)
    ax.set_xlim(0, 184)
    ax.set_ylim(0, 102)
    ax.axis("off")
    ax.text(92, 101.5, "Data flow: camera to merged map (robot A; robot B runs the same agent)",
            ha="center", va="top", fontsize=15, weight="bold")

    # --- sources --------------------------------------------------------------------------
    box(ax, 2, 50, 30, 37, "fleet sim", "pybullet world: walls, obstacles,\nlandmark balls, robots\n\n"
        "sim.py: diff drive, wheel\nodometry noise (seeded)\ncamera.py: RGB-D render\n\n"
        "node.py: the Zenoh shell", face=PROCESS)
    box(ax, 2, 24, 30, 17, "fleet dataset mrclam", "instead of the simulator:\nMR.CLAM files -> odometry\n"
        "and detections (no camera),\nsim/truth and sim/world", face=PROCESS, dashed=True)

    # --- agent A ----------------------------------------------------------------------------
    ax.add_patch(FancyBboxPatch((50, 21), 76, 66, boxstyle="round,pad=0.3,rounding_size=1.0",
                                facecolor=PROCESS, edgecolor=EDGE, linewidth=1.6))
    ax.text(88, 86.3, "fleet agent --robot A   (node.py is its Zenoh shell)", ha="center", va="top",
            fontsize=12, weight="bold")
    box(ax, 53, 64, 18, 17, "detect.py", "OpenCV: HSV blobs\n+ depth -> range,\nbearing of each\n"
        "landmark or marker")
    box(ax, 76, 64, 18, 17, "core.py", "odometry delta ->\ncontrol (v, w, dt);\nMahalanobis gate\n"
        "(gating.py)")
    box(ax, 99, 64, 24, 17, "seif.py", "one SEIF step:\nmotion, measurement,\nrecovery, sparsification")
    box(ax, 76, 43, 18, 14, "behaviour.py", "command from the\nown estimate")
    box(ax, 99, 43, 24, 14, "maps out", "map at 2 Hz, pose at\nevery step, landmarks;\nposterior on request")
    box(ax, 53, 24, 70, 15, "merger", "exchange.py: whose posterior to pull (shared landmarks, sightings)\n"
        "align.py: T_self_peer from common landmarks and sightings (RANSAC / PCM)\n"
        "graph.py: chains of aligned peers;  fusion.py: information-form fusion")

    arrow(ax, (71, 72.5), (76, 72.5))
    arrow(ax, (94, 72.5), (99, 72.5))
    arrow(ax, (111, 64), (111, 57))
    arrow(ax, (101, 64), (94, 53), "pose", label_xy=(96.5, 61), size=8)
    arrow(ax, (111, 43), (111, 39), "own posterior", label_xy=(117.5, 41), size=8)

    # --- sim <-> agent -----------------------------------------------------------------------
    arrow(ax, (32, 77), (53, 75), "robot/A/camera\nnewest only (DROP)", label_xy=(42, 82))
    arrow(ax, (32, 59), (85, 64), "robot/A/odom  FIFO (BLOCK)", label_xy=(43, 57))
    arrow(ax, (76, 49), (32, 53), "robot/A/cmd_vel, /frame_ack (BLOCK)", color="#8e44ad",
          label_xy=(60, 54.5))
    arrow(ax, (32, 34), (50.5, 41), "robot/A/odom +\nrobot/A/detections", ls="--",
          label_xy=(40, 45), color="#7f8c8d")

    # --- peer agent B ------------------------------------------------------------------------
    box(ax, 50, 2, 76, 11, "fleet agent --robot B", "the same process, in its own start frame", face=PROCESS)
    arrow(ax, (68, 13), (68, 24), "robot/B/landmarks, /pose,\n/detections (sightings)", label_xy=(68, 18.5))
    arrow(ax, (106, 24), (106, 13), "get robot/B/posterior\n(queryable, on demand)", style="<|-|>",
          label_xy=(106, 18.5), color="#c0392b")

    # --- launcher / recorder / viewer --------------------------------------------------------
    box(ax, 144, 40, 36, 47, "fleet up", "launcher: starts the agents, then the\nsimulator; restarts a "
        "crashed agent\nfrom its checkpoint\n\nrecorder: subscribes to ** (data\nand liveliness tokens)\n\n"
        "RUN_DIR/recording.mcap\nRUN_DIR/robots/<name>/*.json, *.tum\nrun.json, logs/, state/,\n"
        "report.json, figures/", face=PROCESS)
    box(ax, 144, 18, 36, 13, "viewer (optional)", "fleet up --viewer: Foxglove\nWebSocket on 127.0.0.1",
        face=PROCESS, dashed=True)
    arrow(ax, (123, 51), (144, 62), "robot/A/map, /pose,\n/stats, /landmarks,\n/detections",
          label_xy=(134, 52.5), size=8)
    arrow(ax, (123, 31), (144, 44), "robot/A/merged", label_xy=(133.5, 35), color="#27ae60")
    arrow(ax, (17, 87.5), (162, 87.5), "sim/truth/*, sim/world, sim/clock, sim/status: for evaluation; "
          "no agent reads them", rad=-0.08, label_xy=(92, 96), color="#7f8c8d")
    arrow(ax, (162, 40), (162, 31), "maps, truth,\ncamera", label_xy=(170, 35.5), size=8)

    # --- legend ------------------------------------------------------------------------------
    ax.text(2, 14.5, "Blue boxes: OS processes, each with its own Zenoh\nsession (peers on 127.0.0.1, "
            "multicast off).\nWhite boxes: pure cores (no Zenoh, clocks, files).\n"
            "Arrows between processes: key expressions;\ninside the agent: function calls.\n"
            "Dashed: optional or alternative.", ha="left", va="top", fontsize=9.5, linespacing=1.35)

    fig.savefig(OUT, bbox_inches="tight", facecolor="white")
    print(OUT)


if __name__ == "__main__":
    main()

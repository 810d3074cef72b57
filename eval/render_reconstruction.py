"""`python -m eval.render_reconstruction OUT PNG`: a figure of a `fusion-jax reconstruct` folder.

Left: three keyframes (image, depth, std; from depth/, uncertainty/ and the image folder the summary
names). Right: the point cloud seen from above (projected along the mean of the cameras' down axes,
every n-th point in its colours) with the camera path. Small enough (under 200 KB) to commit.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import plyfile  # noqa: E402

from fusion_jax.data import load_posed_images  # noqa: E402


def render(out: Path, png: Path, max_points: int = 100_000) -> Path:
    summary = json.loads((out / "summary.json").read_text())
    kfs = summary["keyframes"]
    picks = [kfs[i] for i in np.linspace(0, len(kfs) - 1, 3).round().astype(int)]
    images = Path(summary["images"])
    width, height = summary["settings"]["resolution"]
    import fusion_jax as fj

    posed = load_posed_images(
        images,
        summary["poses"],
        format=summary["format"],
        config=fj.FusionConfig(width=width, height=height),
    )
    ply = plyfile.PlyData.read(str(out / "cloud.ply"))["vertex"].data
    step = max(1, len(ply) // max_points)
    v = ply[::step]
    xyz = np.stack([v["x"], v["y"], v["z"]], -1).astype(np.float64)
    rgb = np.stack([v["red"], v["green"], v["blue"]], -1) / 255.0
    # Top-down: "down" is the mean of the cameras' y axes (a head-mounted or hand-held camera is upright).
    down = posed.poses[:, :3, 1].mean(0)
    down /= np.linalg.norm(down)
    a = np.cross(down, posed.poses[0][:3, 2])
    a /= np.linalg.norm(a)
    b = np.cross(a, down)
    centre = posed.poses[:, :3, 3].mean(0)
    plan = np.stack([(xyz - centre) @ a, (xyz - centre) @ b], -1)
    traj = np.stack([(posed.poses[:, :3, 3] - centre) @ a, (posed.poses[:, :3, 3] - centre) @ b], -1)
    order = np.argsort(-((xyz - centre) @ down))  # draw the highest points last (the floor underneath)

    fig = plt.figure(figsize=(13, 6.2), dpi=80)
    grid = fig.add_gridspec(3, 4, width_ratios=[1, 1, 1, 2.3])
    for row, kf in enumerate(picks):
        stem = kf["stem"]
        i = posed.names.index(stem)
        depth = np.load(out / "depth" / f"{stem}.npy")
        std = np.load(out / "uncertainty" / f"{stem}.npy")
        for col, (data, title, kw) in enumerate(
            [
                (posed.images[i], f"keyframe {stem}", {}),
                (depth, "depth (m)", {"cmap": "turbo_r", "vmin": 0.5, "vmax": 6.0}),
                (std, "std (m)", {"cmap": "magma", "vmin": 0.0, "vmax": 1.0}),
            ]
        ):
            ax = fig.add_subplot(grid[row, col])
            im = ax.imshow(data, **kw)
            ax.set_title(title, fontsize=9)
            ax.axis("off")
            if kw:
                fig.colorbar(im, ax=ax, fraction=0.035, pad=0.02).ax.tick_params(labelsize=7)
    ax = fig.add_subplot(grid[:, 3])
    ax.scatter(plan[order, 0], plan[order, 1], c=rgb[order], s=0.4, linewidths=0, rasterized=True)
    ax.plot(traj[:, 0], traj[:, 1], "r-", lw=1.2, label="camera path")
    lo, hi = np.percentile(plan, [1, 99], axis=0)
    pad = 0.1 * (hi - lo)
    ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
    ax.set_ylim(lo[1] - pad[1], hi[1] + pad[1])
    ax.set_aspect("equal")
    ax.set_xlabel("m")
    ax.set_ylabel("m")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(
        f"cloud.ply from above: {summary['points']:,} points, {len(kfs)} keyframes\n"
        f"of {summary['frames']} frames (every {step}th point drawn)",
        fontsize=10,
    )
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png)
    plt.close(fig)
    from PIL import Image  # matplotlib's own dependency

    Image.open(png).convert("RGB").quantize(colors=192, dither=Image.Dither.NONE).save(png, optimize=True)
    return png


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m eval.render_reconstruction", description=__doc__.splitlines()[0]
    )
    p.add_argument("out", help="the output folder of fusion-jax reconstruct")
    p.add_argument("png", help="the figure to write")
    args = p.parse_args(argv)
    print(render(Path(args.out), Path(args.png)))
    return 0


if __name__ == "__main__":
    sys.exit(main())

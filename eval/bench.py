"""`make bench`: timings of the jit-compiled core at 256x192x64 on this machine, against an OpenCV baseline.

Medians of several runs after a warm-up (compilation excluded). Writes results/bench.json.

1. photometric update for one frame: cost volume + per-ray probability + fusion (fusion_jax)
2. the baseline a user would write instead: an OpenCV plane sweep, cv2.remap per depth plane +
   cv2.boxFilter for the 3x3 SSD, on the same images and poses (cost volume only)
3. depth extraction with the chosen solver (``StencilNewton``, an optimistix quasi-Newton solver with
   multigrid-preconditioned CG) to its tolerance, its cost, and how far it is from a 100x tighter solve;
   optimistix L-BFGS on the same volume for comparison
4. the paper's 100-step gradient descent on the same volume, and its cost
5. the prior network's forward pass (shipped compact network; ResNet-50 with random weights)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np

import fusion_jax as fj
from fusion_jax.data import DEFAULT_EVAL_SEED, load_tum, write_synthetic_sequence


def median_ms(fn, repeats: int) -> float:
    jax.block_until_ready(fn())  # warm-up: compile and fill caches
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1e3)


def opencv_plane_sweep(keyframe, reference, k: fj.Intrinsics, reference_from_keyframe: np.ndarray, config):
    """SSD_k(u) of every bin, remapping the reference once per depth plane (what one writes with cv2)."""

    def norm(img):
        return ((img - img.mean()) / max(img.std(), 1e-6)).astype(np.float32)

    kf, ref = norm(keyframe), norm(reference)
    h, w = kf.shape[:2]
    fx, fy, cx, cy = (float(v) for v in (k.fx, k.fy, k.cx, k.cy))
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1)
    rot, t = (
        reference_from_keyframe[:3, :3].astype(np.float32),
        reference_from_keyframe[:3, 3].astype(np.float32),
    )
    rotated = rays @ rot.T
    out = np.empty((config.num_bins, h, w), np.float32)
    ones = np.ones((h, w), np.float32)
    for i, d in enumerate(np.asarray(fj.bin_depths(config))):
        p = d * rotated + t
        z = np.maximum(p[..., 2], 1e-6)
        mx = (fx * p[..., 0] / z + cx).astype(np.float32)
        my = (fy * p[..., 1] / z + cy).astype(np.float32)
        warped = cv2.remap(ref, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        valid = cv2.remap(ones, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        valid *= p[..., 2] > 1e-6
        sq = ((warped - kf) ** 2).sum(-1) * valid
        count = cv2.boxFilter(valid, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
        out[i] = (
            cv2.boxFilter(sq, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
            * 9
            / np.maximum(count, 1)
        )
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m eval.bench", description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--out", default="results/bench.json")
    parser.add_argument("--no-network", action="store_true", help="skip the network forward timings")
    args = parser.parse_args(argv)
    config = fj.FusionConfig()

    folder = write_synthetic_sequence(
        Path("data") / f"synthetic_seed{DEFAULT_EVAL_SEED}", seed=DEFAULT_EVAL_SEED, num_frames=40
    )
    frames = load_tum(folder, config=config, max_frames=4).frames
    kf, ref = frames[0], frames[2]
    k = kf.intrinsics
    prior_name = "ground-truth normals and boundaries with a uniform distribution"
    prior = fj.Prior(
        jnp.full(config.shape + (config.num_bins,), 1.0 / config.num_bins),
        jnp.asarray(np.nan_to_num(kf.normals)),
        jnp.asarray(kf.boundaries),
    )
    network = None
    if not args.no_network:
        from fusion_jax.network import DEFAULT_CHECKPOINT, PriorNetwork

        if DEFAULT_CHECKPOINT.exists():
            network = PriorNetwork.from_checkpoint()
            prior = network.predict(kf.image, kf.intrinsics)
            prior_name = f"shipped network ({network.metadata.get('backbone')})"
    state = fj.init_keyframe(kf.image, kf.world_from_camera, prior, config)
    r = {
        "device": f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind}",
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "jax": jax.__version__,
        "resolution": f"{config.width}x{config.height}x{config.num_bins}",
        "prior": prior_name,
    }

    r["photometric_update_ms"] = median_ms(
        lambda: fj.add_frame(state, ref.image, ref.world_from_camera, k, config).probabilities, args.repeats
    )
    rel = np.linalg.inv(ref.world_from_camera) @ kf.world_from_camera
    r["opencv_plane_sweep_ms"] = median_ms(
        lambda: opencv_plane_sweep(kf.image, ref.image, k, rel, config), args.repeats
    )
    # The two cost volumes agree where both are valid (a check that the baseline does the same work).
    pose_rk = fj.relative_pose(fj.as_pose(kf.world_from_camera), fj.as_pose(ref.world_from_camera))
    ours, valid = fj.photometric_cost_volume(kf.image, ref.image, k, pose_rk, config)
    theirs = np.moveaxis(opencv_plane_sweep(kf.image, ref.image, k, rel, config), 0, -1)
    # Compared where the whole 3x3 patch is valid (border handling differs); cv2.remap interpolates
    # with 5-bit fixed-point weights, hence a small relative difference.
    full = np.asarray(fj.box_sum_3x3(jnp.asarray(valid, jnp.float32))) == 9
    diff = np.abs(np.asarray(ours) - theirs)[full] / np.maximum(np.abs(theirs[full]), 1.0)
    r["cost_volume_max_rel_diff_vs_opencv"] = float(diff.max())

    for f in frames[1:]:
        state = fj.add_frame(state, f.image, f.world_from_camera, k, config)

    def extract(solver, cfg=config):
        return fj.extract(state, k, cfg, "normals", "argmax", solver)

    def measure(key, solver, cfg=config):
        """Record ``key``_ms (median), _cost and _steps of one extraction; return its result."""
        result = extract(solver, cfg)
        r[f"{key}_ms"] = median_ms(lambda: extract(solver, cfg).depth, args.repeats)
        r[f"{key}_cost"] = float(result.cost)
        r[f"{key}_steps"] = int(result.steps)
        return result

    # The chosen solver (structured Newton, multigrid CG) to its tolerance; L-BFGS and the paper's GD.
    newton = measure("extraction", "newton")
    measure("lbfgs", "lbfgs")
    measure("gd100", "gd")
    r["argmax_cost"] = float(extract("none").cost)
    # The same solver stopped at a budget of 4 steps (not converged), for the record.
    measure("extraction_4steps", "newton", dataclasses.replace(config, solver_max_steps=4))
    # How converged: the same solve with a 100x tighter tolerance (L1-rel between the two depth maps).
    tight = extract(
        "newton", dataclasses.replace(config, solver_rtol=1e-6, solver_atol=1e-6, solver_max_steps=200)
    )
    r["extraction_l1_rel_to_tight_solve"] = float(jnp.mean(jnp.abs(newton.depth - tight.depth) / tight.depth))
    r["extraction_tight_cost"] = float(tight.cost)
    if network is not None and "lambda_normal" in network.metadata:
        # The weight ``make eval`` uses with the shipped network (calibrated, stored in the checkpoint).
        lam = float(network.metadata["lambda_normal"])
        r["extraction_calibrated_lambda"] = lam
        measure("extraction_calibrated", "newton", dataclasses.replace(config, lambda_normal=lam))

    if not args.no_network:
        from fusion_jax.network import DepthPriorNet

        image = jnp.asarray(kf.image)[None]
        if network is not None:
            r["network_forward_ms"] = median_ms(lambda: network.outputs(image)["logits"], args.repeats)
            r["network_backbone"] = network.metadata.get("backbone")
        model = DepthPriorNet(backbone="resnet50")
        variables = model.init(jax.random.PRNGKey(0), image, train=False)
        apply = jax.jit(lambda v, x: model.apply(v, x, train=False))
        r["network_forward_resnet50_ms"] = median_ms(
            lambda: apply(variables, image)["logits"], max(3, args.repeats // 2)
        )

    r["photometric_speedup_vs_opencv"] = r["opencv_plane_sweep_ms"] / r["photometric_update_ms"]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(r, indent=1) + "\n")
    width = max(len(key) for key in r)
    print(f"{'measure':<{width}} | value")
    print("-" * width + "-|------")
    for key, value in r.items():
        print(f"{key:<{width}} | {value:.4g}" if isinstance(value, float) else f"{key:<{width}} | {value}")
    print(f"written {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

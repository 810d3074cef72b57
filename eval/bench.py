"""`make bench`: timings of the jit-compiled core at 256x192x64 on this machine, against an OpenCV baseline.

Medians of several runs after a warm-up (compilation excluded); the timings that a target's ratio
compares run in the same rounds, one call of each in turn (``interleaved_ms``). Writes
results/bench.json, with its provenance (``eval.provenance``) and, for the ratios with a target
(``TARGETS``), whether it was met.

1. photometric update for one frame: cost volume + per-ray probability + fusion (fusion_jax)
2. the baseline a user would write instead: an OpenCV plane sweep, cv2.remap per depth plane +
   cv2.boxFilter for the 3x3 SSD, on the same images and poses (cost volume only)
3. depth extraction with the chosen solver (``StencilNewton``, an optimistix quasi-Newton solver with
   multigrid-preconditioned CG) to its tolerance, its cost, and how much a solve continued from its
   result (100x tighter tolerance, no momentum) still changes; optimistix L-BFGS on the same volume for
   comparison. Every solve records its steps, whether it converged and why it stopped (``_stop``:
   converged, step cap, divergence, line search; ``fj.stop_reason``)
4. the paper's 100-step gradient descent on the same volume, and its cost; both again at the calibrated
   settings ``make eval`` uses with the network (its lambda_normal and the extraction's stopping rule
   fitted with it, ``PriorNetwork.extraction_solver``; volumes fused with its likelihood calibration),
   with both costs and, for the record, StencilNewton to convergence there; and an OpenCV homography
   sweep (cv2.warpPerspective per plane) as a second baseline
5. the prior network's forward pass (shipped compact network; ResNet-50 with random weights)
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import fusion_jax as fj
from fusion_jax.data import DEFAULT_EVAL_SEED, load_tum, write_synthetic_sequence

from .priors import solver_name
from .provenance import command_line, provenance

# The ratios the benchmark has a target for: key -> the largest value that meets it.
TARGETS = {"photometric_vs_homography_sweep": 0.25, "extraction_calibrated_vs_gd100": 0.5}


ALWAYS_REFINE = fj.RotationRefinement(max_parallax=float("inf"))


def target_verdicts(r: dict) -> dict[str, dict]:
    """For each ``TARGETS`` key ``r`` has: the target, the value and whether the value met it."""
    return {
        key: {"max": limit, "value": r[key], "met": bool(r[key] <= limit)}
        for key, limit in TARGETS.items()
        if key in r
    }


def median_ms(fn, repeats: int) -> float:
    return interleaved_ms({"fn": fn}, repeats)["fn"]


def interleaved_ms(fns: dict, repeats: int) -> dict[str, float]:
    """The median time of each of ``fns`` (name -> function) in ms, each run once per round, in turn.

    A ratio with a target compares two of them: timed in the same rounds, both see the same state of
    the machine (clock speed, the other core's load, caches), where two phases timed one after the other
    on a shared 2-core box can each catch a different one."""
    for fn in fns.values():
        jax.block_until_ready(fn())  # warm-up: compile and fill caches
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t = time.perf_counter()
            jax.block_until_ready(fn())
            times[name].append(time.perf_counter() - t)
    return {name: float(np.median(ts) * 1e3) for name, ts in times.items()}


def _ssd_3x3(warped, kf, valid):
    """The 3x3 SSD of the valid pixels, scaled to 9 samples (as ``fj.photometric_cost_volume``)."""
    sq = ((warped - kf) ** 2).sum(-1) * valid
    count = cv2.boxFilter(valid, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
    box = cv2.boxFilter(sq, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
    return box * 9 / np.maximum(count, 1)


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
        out[i] = _ssd_3x3(warped, kf, valid)
    return out


def opencv_homography_sweep(
    keyframe, reference, k: fj.Intrinsics, reference_from_keyframe: np.ndarray, config
):
    """SSD_k(u) of every bin with one cv2.warpPerspective per depth plane (the fast way with cv2).

    The keyframe's fronto-parallel plane z = d maps keyframe pixels to reference pixels by the plane
    homography H_d = K (R + t n^T / d) K^-1, n = (0, 0, 1): X_r = R X + t = (R + t n^T / d) X for n^T X = d.
    ``WARP_INVERSE_MAP`` makes dst(u) = src(H_d u), i.e. the reference sampled where the keyframe pixel
    lands, as in our cost volume. The third row of H_d u is z_r / d (K's third row is (0, 0, 1)), affine
    in u: when it is positive at the four corners the whole plane is in front of the reference camera.
    Frames are undistorted (no lens model).
    """

    def norm(img):
        return ((img - img.mean()) / max(img.std(), 1e-6)).astype(np.float32)

    kf, ref = norm(keyframe), norm(reference)
    h, w = kf.shape[:2]
    kmat = np.asarray(k.matrix(), np.float64)
    kinv = np.linalg.inv(kmat)
    rot, t = reference_from_keyframe[:3, :3], reference_from_keyframe[:3, 3]
    n = np.array([0.0, 0.0, 1.0])
    ones = np.ones((h, w), np.float32)
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], np.float64).T
    out = np.empty((config.num_bins, h, w), np.float32)
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    for i, d in enumerate(np.asarray(fj.bin_depths(config), np.float64)):
        hom = kmat @ (rot + np.outer(t, n) / d) @ kinv
        warped = cv2.warpPerspective(ref, hom, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT)
        valid = cv2.warpPerspective(
            ones, hom, (w, h), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT
        )
        if not np.all(hom[2] @ corners > 1e-6 / d):  # part of the plane is behind the reference camera
            v, u = np.mgrid[0:h, 0:w]
            valid *= (hom[2, 0] * u + hom[2, 1] * v + hom[2, 2]) > 1e-6 / d
        out[i] = _ssd_3x3(warped, kf, valid)
    return out


def cost_volume_rel_diff(ours, valid, theirs) -> float:
    """Max relative difference of two (H, W, K) cost volumes where the whole 3x3 patch is valid (border
    handling differs); OpenCV interpolates with 5-bit fixed-point weights, hence a small difference."""
    full = np.asarray(fj.box_sum_3x3(jnp.asarray(valid, jnp.float32))) == 9
    diff = np.abs(np.asarray(ours) - theirs)[full] / np.maximum(np.abs(theirs[full]), 1.0)
    return float(diff.max())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m eval.bench", description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--out", default="results/bench.json")
    parser.add_argument("--no-network", action="store_true", help="skip the network forward timings")
    parser.add_argument(
        "--checkpoint", default=None, help="prior network checkpoint (default: the shipped one)"
    )
    args = parser.parse_args(argv)
    from fusion_jax.data._xla_cache import enable_persistent_cache

    enable_persistent_cache()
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
    network = source = None
    if not args.no_network:
        from fusion_jax.network import DEFAULT_CHECKPOINT

        from .priors import NetworkPriorSource

        if args.checkpoint is not None or DEFAULT_CHECKPOINT.exists():
            source = NetworkPriorSource(config, args.checkpoint)
            network = source.network
            prior = network.predict(kf.image, kf.intrinsics)
            prior_name = f"{'shipped ' if args.checkpoint is None else ''}network ({source.name})"
    state = fj.init_keyframe(kf.image, kf.pose, prior, config)
    r = {
        **provenance(command_line("eval.bench", argv)),
        "resolution": f"{config.width}x{config.height}x{config.num_bins}",
        "prior": prior_name,
    }

    rel = np.linalg.inv(ref.world_from_camera) @ kf.world_from_camera

    # The update and its OpenCV baselines in the same rounds (``interleaved_ms``): their ratio is a target.
    pair = (kf.image, ref.image, k, rel, config)  # the baselines' arguments
    times = interleaved_ms(
        {
            "photometric_update_ms": lambda: (
                fj.add_frame(state, ref.image, ref.pose, k, config).probabilities
            ),
            "opencv_plane_sweep_ms": lambda: opencv_plane_sweep(*pair),
            "opencv_homography_sweep_ms": lambda: opencv_homography_sweep(*pair),
            # The search run whatever the parallax (the bench pair's may be above the fitted gate).
            "pose_refinement_ms": lambda: (
                fj.refine_pose(state, ref.image, ref.pose, k, config, refinement=ALWAYS_REFINE).wxyz_xyz
            ),
        },
        args.repeats,
    )
    r.update(times)
    # The cost volumes agree where both are valid (a check that the baselines do the same work).
    pose_rk = fj.relative_pose(kf.pose, ref.pose)
    ours, valid = fj.photometric_cost_volume(kf.image, ref.image, k, pose_rk, config)
    theirs = np.moveaxis(opencv_plane_sweep(kf.image, ref.image, k, rel, config), 0, -1)
    r["cost_volume_max_rel_diff_vs_opencv"] = cost_volume_rel_diff(ours, valid, theirs)
    theirs = np.moveaxis(opencv_homography_sweep(kf.image, ref.image, k, rel, config), 0, -1)
    r["cost_volume_max_rel_diff_vs_homography"] = cost_volume_rel_diff(ours, valid, theirs)

    for f in frames[1:]:
        state = fj.add_frame(state, f.image, f.pose, k, config)

    def extract(solver, st=state, weight=fj.NormalRegulariser.paper_weight):
        regulariser = fj.NormalRegulariser.from_prior(st.prior, weight=weight)
        return fj.extract_depth(st.probabilities, k, config, regulariser=regulariser, solver=solver)

    def measure(key, solver, st=state, weight=fj.NormalRegulariser.paper_weight, timed=True):
        """Record ``key``_ms (median; ``timed=False``: the caller times it), _cost, _steps, _converged and
        _stop (why it stopped) of one extraction; return it."""
        result = extract(solver, st, weight)
        if timed:
            r[f"{key}_ms"] = median_ms(lambda: extract(solver, st, weight).depth, args.repeats)
        r[f"{key}_cost"] = float(result.cost)
        r[f"{key}_steps"] = int(result.steps)
        r[f"{key}_converged"] = bool(result.converged)
        r[f"{key}_stop"] = fj.stop_reason(result.result)
        return result

    def continue_solve(key, extraction, st=state, weight=fj.NormalRegulariser.paper_weight):
        """How converged ``extraction`` is: the solve continued from its depth map with a 100x tighter
        tolerance and no momentum (a fresh model: it runs at least its first two steps, where the same
        solve with a tighter tolerance can stop at the same float32 iterate and so check nothing).
        Records the continued solve's steps and stop, the L1-rel between the two maps and the relative
        cost drop."""
        regulariser = fj.NormalRegulariser.from_prior(st.prior, weight=weight)
        cost = fj.extraction_cost(st.probabilities, k, config, regulariser)
        tight = fj.StencilNewton(rtol=1e-6, atol=1e-6, max_steps=200, momentum=0.0)
        further = eqx.filter_jit(tight.solve)(cost, extraction.depth)
        r[f"{key}_continued_steps"] = int(further.steps)
        r[f"{key}_continued_stop"] = fj.stop_reason(further.result)
        r[f"{key}_l1_rel_to_continued"] = float(
            jnp.mean(jnp.abs(extraction.depth - further.depth) / further.depth)
        )
        drop = (extraction.cost - further.cost) / jnp.abs(extraction.cost)
        r[f"{key}_continued_cost_drop_rel"] = float(drop)

    # The chosen solver (structured Newton, multigrid CG) to its tolerance; L-BFGS and the paper's GD.
    newton = measure("extraction", fj.StencilNewton())
    measure("lbfgs", fj.HierarchicalLBFGS())
    measure("gd100", fj.PaperGD())
    r["argmax_cost"] = float(extract(fj.NoSolver()).cost)
    # The same solver stopped at a budget of 4 steps (not converged), for the record.
    measure("extraction_4steps", fj.StencilNewton(max_steps=4))
    continue_solve("extraction", newton)
    if source is not None and source.lambda_normal is not None:
        # What ``make eval`` runs with this network: its calibrated lambda (stored in the checkpoint) on
        # volumes fused with its fitted likelihood calibration (when it has one), the same 3 frames.
        lam = source.lambda_normal
        cal = source.calibration
        cal_state = fj.init_keyframe(kf.image, kf.pose, prior, config, calibration=cal)
        r["photometric_update_calibrated_ms"] = median_ms(
            lambda: fj.add_frame(cal_state, ref.image, ref.pose, k, config).probabilities,
            args.repeats,
        )
        for f in frames[1:]:
            cal_state = fj.add_frame(cal_state, f.image, f.pose, k, config)
        r["extraction_calibrated_lambda"] = lam
        r["calibrated_settings"] = (
            f"lambda_normal = {lam:g}, likelihood calibration: {source.calibration_name}, extraction: "
            f"{solver_name(source.extraction_solver)}"
        )
        # The shipped extraction: the stopping rule fitted with lambda (train.calibrate_extraction).
        solvers = {
            "extraction_calibrated": source.extraction_solver,
            "gd100_calibrated": fj.PaperGD(),
            "converged_calibrated": fj.StencilNewton(max_steps=1000),
        }
        results = {key: measure(key, s, cal_state, lam, timed=False) for key, s in solvers.items()}
        continue_solve("extraction_calibrated", results["extraction_calibrated"], cal_state, lam)
        # The three in the same rounds (``interleaved_ms``): the shipped one's ratio to GD100 is a target.
        times = interleaved_ms(
            {f"{key}_ms": (lambda s=s: extract(s, cal_state, lam).depth) for key, s in solvers.items()},
            args.repeats,
        )
        r.update(times)
        r["extraction_calibrated_vs_gd100"] = r["extraction_calibrated_ms"] / r["gd100_calibrated_ms"]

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
    r["photometric_vs_homography_sweep"] = r["photometric_update_ms"] / r["opencv_homography_sweep_ms"]
    r["targets"] = target_verdicts(r)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(r, indent=1) + "\n")
    width = max(len(key) for key in r)
    print(f"{'measure':<{width}} | value")
    print("-" * width + "-|------")
    for key, value in r.items():
        if key in r["targets"]:
            t = r["targets"][key]
            value = f"{value:.4g} (target <= {t['max']:g}: {'met' if t['met'] else 'MISSED'})"
        print(f"{key:<{width}} | {value:.4g}" if isinstance(value, float) else f"{key:<{width}} | {value}")
    print(f"written {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

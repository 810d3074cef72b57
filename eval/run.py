"""Run the mapper with ground-truth poses over a sequence and score every ablation of the paper's tables.

All variants share one keyframe schedule (driven by the full system: fused, with warping), so each
table compares the same keyframes:

    volume          prior                   photometric frames   warping
    network         network                 no                   -
    network_scaled  network, scale-adapted  only for its scale   -
    constant        training histogram      no                   -
    photometric     uniform                 yes                  yes
    fused           network, scale-adapted  yes                  yes
    fused_nowarp    network, scale-adapted  yes                  no

"scale-adapted": the prior source's scale model (``fj.ScaleAdaptation`` for the shipped network, whose
estimate of the prior's scale the fused frames update; ``fj.FixedScale()`` with ``--no-scale-adapt``, and
then network_scaled is the network row again). network_scaled is the fused volume's prior alone at its
final scale estimate (``fj.prior_volume``): what the frames taught the prior's scale, without their depth
evidence.

Every keyframe's depth maps are extracted after its last reference frame (see VARIANTS for the
extraction of each table row) and compared with the keyframe's ground-truth depth.
"""

from __future__ import annotations

import dataclasses
import os
import time
from concurrent.futures import ThreadPoolExecutor

import equinox as eqx
import jax
import numpy as np
from tqdm import tqdm

import fusion_jax as fj
from fusion_jax.data import Frame

from .metrics import average_metrics, depth_metrics, error_sums, pooled_metrics
from .priors import PriorSource, solver_name
from .probabilistic import (
    average_probabilistic,
    pool_probabilistic_sums,
    probabilistic_from_sums,
    row_scores,
    volume_scores,
)

# (table, row) -> (volume, regulariser, init, solver). The regulariser is a class, built for each keyframe
# from its volume's prior (``from_prior``: the normal term reads the prior's normals and boundaries). The
# paper initialises the photometric-only optimisation at the expected depth (its argmax is too noisy on
# textureless surfaces).
_NEWTON = fj.StencilNewton()
VARIANTS: dict[
    tuple[str, str], tuple[str, type[fj.AbstractRegulariser], str, fj.AbstractExtractionSolver]
] = {
    ("fusion", "network"): ("network", fj.NormalRegulariser, "argmax", _NEWTON),
    ("fusion", "network_scaled"): ("network_scaled", fj.NormalRegulariser, "argmax", _NEWTON),
    ("fusion", "constant"): ("constant", fj.NormalRegulariser, "argmax", _NEWTON),
    ("fusion", "photometric"): ("photometric", fj.NormalRegulariser, "expected", _NEWTON),
    ("fusion", "fused"): ("fused", fj.NormalRegulariser, "argmax", _NEWTON),
    ("regularisation", "none"): ("fused", fj.NoRegulariser, "argmax", fj.NoSolver()),
    ("regularisation", "smoothing"): ("fused", fj.NoRegulariser, "argmax", _NEWTON),
    ("regularisation", "tv"): ("fused", fj.TVRegulariser, "argmax", _NEWTON),
    ("regularisation", "normals"): ("fused", fj.NormalRegulariser, "argmax", _NEWTON),
    ("warping", "off"): ("fused_nowarp", fj.NormalRegulariser, "argmax", _NEWTON),
    ("warping", "on"): ("fused", fj.NormalRegulariser, "argmax", _NEWTON),
}
PHOTOMETRIC_VOLUMES = ("photometric", "fused", "fused_nowarp")


@dataclasses.dataclass
class KeyframeResult:
    """What one keyframe leaves for the report: its metrics, depth maps and a few volumes."""

    index: int
    name: str
    frames_fused: int
    metrics: dict[tuple[str, str], dict[str, float]]
    sums: dict[tuple[str, str], dict[str, float]]
    # Each row's extraction: steps, converged, stop_reason and stopped_by_rule (stopped at the fitted budget)
    solves: dict[tuple[str, str], dict[str, int | bool | str]]
    image: np.ndarray
    gt: np.ndarray
    # The fused volume's estimate of the prior's scale (factor and std of its log), and, as a diagnostic
    # only (never read by the method), the oracle: median(GT) / median(network-only expected depth).
    scale: dict[str, float]
    depths: dict[tuple[str, str], np.ndarray]
    pixels: np.ndarray  # (4, 2) probe pixels (y, x)
    volumes: dict[str, np.ndarray]  # each volume's distributions at the probe pixels
    # Per row: NLL, ECE, coverage, AUSE (eval/probabilistic.py); per volume: its poolable sums, and the
    # std (m) and entropy (nats) maps; per row: its sparsification curves.
    probabilistic: dict[tuple[str, str], dict[str, float]] = dataclasses.field(default_factory=dict)
    probabilistic_sums: dict[str, dict] = dataclasses.field(default_factory=dict)
    uncertainty: dict[str, dict[str, np.ndarray]] = dataclasses.field(default_factory=dict)
    sparsification: dict[tuple[str, str], dict[str, np.ndarray]] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class EvaluationResult:
    keyframes: list[KeyframeResult]
    frames: int
    wall_time_s: float
    prior: str
    lambda_normal: float | None = None
    calibration: str = "paper"
    scale_model: str = "fixed"
    pose_refinement: str = "none"  # repr of the frames' ``fj.AbstractPoseRefinement``
    extraction: str | None = None  # the normal term's extraction solver (``eval.priors.solver_name``)
    # Wall time of each stage, in seconds: network (priors), photometric (add_frame and the keyframe
    # policy's inlier test), warping (new keyframes from old volumes), extraction.
    stage_times_s: dict[str, float] = dataclasses.field(default_factory=dict)
    dropped: dict[str, int] = dataclasses.field(default_factory=dict)
    # How the run was made, for the README's generated results (eval/readme.py).
    command: str | None = None
    machine: dict[str, str | int] = dataclasses.field(default_factory=dict)

    def unconverged(self) -> dict[str, int]:
        """Per table row "table/row", the number of keyframes whose extraction stopped unconverged, other
        than at the fitted budget of its stopping rule (``stopped_by_rule``: that is the rule, not a
        failure)."""
        return self._count(lambda s: not s["converged"] and not s.get("stopped_by_rule", False))

    def stopped_by_rule(self) -> dict[str, int]:
        """Per table row "table/row", the number of keyframes whose extraction its fitted step budget
        stopped (stop reason "budget")."""
        return self._count(lambda s: s.get("stopped_by_rule", False))

    def _count(self, which) -> dict[str, int]:
        out = {}
        for t, r in VARIANTS:
            n = sum(1 for k in self.keyframes if (t, r) in k.solves and which(k.solves[(t, r)]))
            if n:
                out[f"{t}/{r}"] = n
        return out

    def rows(self, table: str) -> list[str]:
        """The rows of ``table`` that every keyframe has (no "constant" row without a histogram)."""
        return [r for (t, r) in VARIANTS if t == table and all((t, r) in k.metrics for k in self.keyframes)]

    def table(self, name: str) -> dict[str, dict[str, float]]:
        """Each row's metrics (depth and probabilistic), averaged over keyframes."""
        return {
            row: average_metrics([k.metrics[(name, row)] for k in self.keyframes])
            | average_probabilistic([k.probabilistic[(name, row)] for k in self.keyframes])
            for row in self.rows(name)
        }

    def pooled(self, name: str) -> dict[str, dict[str, float]]:
        """Each row's metrics over all valid pixels of all keyframes together (AUSE: not poolable)."""
        return {
            row: pooled_metrics([k.sums[(name, row)] for k in self.keyframes])
            | probabilistic_from_sums(
                pool_probabilistic_sums(
                    [k.probabilistic_sums[VARIANTS[(name, row)][0]] for k in self.keyframes]
                )
            )
            for row in self.rows(name)
        }


class _Stopwatch:
    """Seconds spent per stage; each stage blocks on its JAX results so async dispatch is not misbooked.

    ``run_all`` runs independent calls of one stage (the extractions of a keyframe's rows) in ``pool``'s
    threads. XLA:CPU runs an extraction's small per-step programs on about one core, and JAX releases the
    GIL while they run: on the 2-core machine the extractions of fr1/rpy's first 40 frames took 23-25 s
    in two threads against 33-38 s one after the other. Each result is the same program's result,
    whatever the order.
    """

    def __init__(self, pool: ThreadPoolExecutor | None = None):
        self.times = {"network": 0.0, "pose": 0.0, "photometric": 0.0, "warping": 0.0, "extraction": 0.0}
        self.pool = pool

    def run(self, stage: str, fn, *args, **kwargs):
        start = time.perf_counter()
        out = jax.block_until_ready(fn(*args, **kwargs))
        self.times[stage] += time.perf_counter() - start
        return out

    def run_all(self, stage: str, calls: list) -> list:
        """[call() for call in calls], concurrently when there is a pool; the stage's wall time is booked."""
        start = time.perf_counter()
        if self.pool is None or len(calls) < 2:
            out = [jax.block_until_ready(call()) for call in calls]
        else:
            out = list(self.pool.map(lambda call: jax.block_until_ready(call()), calls))
        self.times[stage] += time.perf_counter() - start
        return out


class _Keyframe:
    """The five volumes of the current keyframe."""

    def __init__(
        self,
        index,
        frame: Frame,
        prior_source: PriorSource,
        config,
        previous: _Keyframe | None,
        clock: _Stopwatch,
        weights: dict[type[fj.AbstractRegulariser], dict[str, float]],
        solvers: dict[type[fj.AbstractRegulariser], fj.AbstractExtractionSolver],
    ):
        self.index, self.frame, self.config, self.clock = index, frame, config, clock
        self.weights = weights  # each regulariser class's constructor keywords (its weight)
        self.solvers = solvers  # a regulariser class's own extraction solver, over VARIANTS' (its rule)
        prior = clock.run("network", prior_source, frame.image, frame.intrinsics)
        # Photometric-only: the uniform distribution, with the network's normals for the regulariser.
        photometric_prior = fj.Prior(fj.uniform_prior(config).probabilities, prior.normals, prior.boundaries)
        constant = prior_source.constant(prior)
        image, pose = frame.image, frame.pose
        warp = "warping" if previous is not None else "photometric"
        # The likelihood model (the paper's or the fitted one); the constant-prior baseline stays raw.
        self.calibration = cal = prior_source.calibration
        self.scale_model = scale = prior_source.scale_model
        # The sequence's running scale estimate lives in the fused chain; the no-warp ablation gets it too
        # (it leaves out the warped volume, not what the sequence taught about the prior's scale).
        handed = None if previous is None else fj.sequence_scale(previous.states["fused"])
        self.states = {
            "network": fj.init_keyframe(image, pose, prior, config, calibration=cal),
            "photometric": self._warped_start(
                "photometric", photometric_prior, previous, warp, fj.FixedScale()
            ),
            "fused": self._warped_start("fused", prior, previous, warp, scale),
            "fused_nowarp": fj.init_keyframe(
                image, pose, prior, config, calibration=cal, scale=scale, scale_sequence=handed
            ),
        }
        if constant is not None:
            self.states["constant"] = fj.init_keyframe(image, pose, constant, config)

    def _warped_start(self, name: str, prior, previous: _Keyframe | None, stage: str, scale):
        """The volume ``name`` of a new keyframe: ``prior`` fused with the previous keyframe's, warped."""
        return self.clock.run(
            stage,
            fj.init_keyframe,
            self.frame.image,
            self.frame.pose,
            prior,
            self.config,
            previous=previous and previous.states[name],
            intrinsics=self.frame.intrinsics,
            calibration=self.calibration,
            scale=scale,
        )

    @property
    def frames_fused(self) -> int:
        return int(self.states["fused"].frames_fused)

    def refined_pose(self, frame: Frame, refinement: fj.AbstractPoseRefinement):
        """The frame's pose refined against this keyframe (``fj.refine_pose``) under the fused volume's
        prior; every volume of the keyframe fuses the frame at this one pose (they share one cost volume)."""
        return self.clock.run(
            "pose",
            fj.refine_pose,
            self.states["fused"],
            frame.image,
            frame.pose,
            frame.intrinsics,
            self.config,
            refinement=refinement,
        )

    def add(self, frame: Frame, pose):
        # The photometric volumes share the keyframe's image and pose and the frames they fused, so one
        # log-likelihood per frame (one cost volume) serves them all (``fj.frame_log_likelihood``); made
        # from the fused volume's state, it carries what that volume's scale model reads.
        log_l = self.clock.run(
            "photometric",
            fj.frame_log_likelihood,
            self.states["fused"],
            frame.image,
            pose,
            frame.intrinsics,
            self.config,
        )
        for name in PHOTOMETRIC_VOLUMES:
            self.states[name] = self.clock.run(
                "photometric", fj.fuse_frame, self.states[name], log_l, self.config
            )

    def finish(self, pixels: np.ndarray) -> KeyframeResult:
        gt = self.frame.depth
        fused = self.states["fused"]
        # The scale-adapted prior alone: the fused keyframe's prior factor at its final scale estimate.
        self.states["network_scaled"] = eqx.tree_at(lambda s: s.probabilities, fused, fj.prior_volume(fused))
        metrics, sums, depths, solves, cache = {}, {}, {}, {}, {}
        scores, probabilistic, sparsification = {}, {}, {}
        rows = {
            key: (volume, reg, init, self.solvers.get(reg, solver))
            for key, (volume, reg, init, solver) in VARIANTS.items()
            if volume in self.states
        }
        specs = list(dict.fromkeys(rows.values()))  # each distinct extraction once, in table order

        def solve(spec):
            volume, regulariser, init, solver = spec
            state = self.states[volume]
            return lambda: fj.extract_depth(
                state.probabilities,
                self.frame.intrinsics,
                self.config,
                regulariser=regulariser.from_prior(state.prior, **self.weights.get(regulariser, {})),
                solver=solver,
                init=init,
            )

        for spec, e in zip(specs, self.clock.run_all("extraction", [solve(s) for s in specs]), strict=True):
            reason = fj.stop_reason(e.result)
            solve_record = {
                "steps": int(e.steps),
                "converged": bool(e.converged),
                "stop_reason": reason,
                "stopped_by_rule": reason == "budget",
            }
            cache[spec] = (np.asarray(e.depth), solve_record)
        for key, spec in rows.items():
            volume = spec[0]
            depths[key], solves[key] = cache[spec]
            metrics[key] = depth_metrics(depths[key], gt)
            sums[key] = error_sums(depths[key], gt)
            if volume not in scores:
                scores[volume] = volume_scores(self.states[volume].probabilities, gt, self.config)
            probabilistic[key], sparsification[key] = row_scores(scores[volume], depths[key], gt)
        for name in ("network", "photometric", "fused"):
            depths[("argmax", name)] = np.asarray(
                fj.argmax_depth(self.states[name].probabilities, self.config)
            )
        volumes = {n: np.asarray(s.probabilities)[pixels[:, 0], pixels[:, 1]] for n, s in self.states.items()}
        network_depth = np.asarray(fj.expected_depth(self.states["network"].probabilities, self.config))
        ok = (gt > 0) & np.isfinite(gt)
        scale = {
            "factor": float(fused.scale.factor),
            "log_std": float(fused.scale.std),
            "oracle_median_ratio": float(np.median(gt[ok]) / np.median(network_depth[ok]))
            if ok.any()
            else None,
        }
        return KeyframeResult(
            self.index,
            self.frame.name,
            self.frames_fused,
            metrics,
            sums,
            solves,
            self.frame.image,
            gt,
            scale,
            depths,
            pixels,
            volumes,
            probabilistic=probabilistic,
            probabilistic_sums={v: sc["sums"] for v, sc in scores.items()},
            uncertainty={v: {"std": sc["std"], "entropy": sc["entropy"]} for v, sc in scores.items()},
            sparsification=sparsification,
        )


def probe_pixels(gt: np.ndarray, count: int = 4) -> np.ndarray:
    """``count`` pixels with valid ground truth, spread over the image (for the PDF figure)."""
    h, w = gt.shape
    out = []
    for fy, fx in [(0.3, 0.25), (0.3, 0.75), (0.7, 0.25), (0.7, 0.75), (0.5, 0.5)][:count]:
        y, x = int(fy * h), int(fx * w)
        ys, xs = np.nonzero(gt > 0.1)
        if len(ys):
            j = np.argmin((ys - y) ** 2 + (xs - x) ** 2)
            y, x = ys[j], xs[j]
        out.append((y, x))
    return np.asarray(out)


ROTATION_REFINEMENT = fj.RotationRefinement()


def evaluate_sequence(
    frames: list[Frame],
    prior_source: PriorSource,
    config: fj.FusionConfig,
    *,
    lambda_normal: float | None = None,
    pose_refinement: fj.AbstractPoseRefinement = ROTATION_REFINEMENT,
    progress: bool = True,
) -> EvaluationResult:
    """Map the sequence keyframe by keyframe (keyframe policy: ``fj.inlier_fraction``) and score all variants.

    ``lambda_normal``: the normal term's weight in every "Normals" row (TV keeps the paper's weight); None
    is the prior source's (its fitted lambda), else the paper's. The source's extraction solver (a
    stopping rule fitted with its lambda) serves only that lambda; at another the normal term is solved
    with ``fj.StencilNewton()``, as ``python -m eval --lambda-normal`` does.
    ``pose_refinement``: how each frame's pose is corrected against its keyframe before the inlier test
    and the fusion (``fj.refine_pose``; ``fj.NoPoseRefinement()`` keeps the given poses, as the paper does).

    The first frame after a new keyframe is always fused; from then on a frame whose inlier fraction
    against the fused volume drops below ``config.keyframe_inlier_fraction`` starts a new keyframe.
    A keyframe that fused no reference frame (the last frame of a sequence) is not scored.
    """
    start = time.perf_counter()
    with ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
        return _evaluate(
            frames, prior_source, config, lambda_normal, pose_refinement, progress, _Stopwatch(pool), start
        )


def normal_term(
    prior_source: PriorSource, lambda_normal: float | None = None
) -> tuple[float, fj.AbstractExtractionSolver]:
    """(lambda, extraction solver) of the "Normals" rows: ``lambda_normal``, None the source's fitted one
    (else the paper's); the source's solver (a stopping rule fitted with its lambda) at that lambda only,
    ``fj.StencilNewton()`` at another."""
    fitted = prior_source.lambda_normal
    if lambda_normal is None:
        lambda_normal = fj.NormalRegulariser.paper_weight if fitted is None else fitted
    return lambda_normal, prior_source.extraction_solver if lambda_normal == fitted else fj.StencilNewton()


def _evaluate(frames, prior_source, config, lambda_normal, refinement, progress, clock, start):
    lambda_normal, solver = normal_term(prior_source, lambda_normal)
    weights = {fj.NormalRegulariser: {"weight": lambda_normal}}
    solvers = {fj.NormalRegulariser: solver}
    results: list[KeyframeResult] = []
    current: _Keyframe | None = None
    pixels = None
    for i, frame in enumerate(tqdm(frames, desc="frames", unit="frame", disable=not progress)):
        pose = None if current is None else current.refined_pose(frame, refinement)
        if current is not None and current.frames_fused >= 1:
            fraction = clock.run(
                "photometric",
                fj.inlier_fraction,
                current.states["fused"],
                frame.image,
                pose,
                frame.intrinsics,
                config,
            )
            if fj.needs_new_keyframe(fraction, config):
                results.append(current.finish(pixels))
                current = _Keyframe(
                    i,
                    frame,
                    prior_source,
                    config,
                    previous=current,
                    clock=clock,
                    weights=weights,
                    solvers=solvers,
                )
                pixels = probe_pixels(frame.depth)
                continue
        if current is None:
            current = _Keyframe(
                i, frame, prior_source, config, previous=None, clock=clock, weights=weights, solvers=solvers
            )
            pixels = probe_pixels(frame.depth)
            continue
        current.add(frame, pose)
    if current is not None and current.frames_fused >= 1:
        results.append(current.finish(pixels))
    return EvaluationResult(
        results,
        len(frames),
        time.perf_counter() - start,
        prior_source.name,
        stage_times_s=clock.times,
        calibration=prior_source.calibration_name,
        scale_model=prior_source.scale_name,
        pose_refinement=repr(refinement),
        lambda_normal=lambda_normal,
        extraction=solver_name(solver),
    )

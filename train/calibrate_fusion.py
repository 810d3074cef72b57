"""`python -m train.calibrate_fusion CKPT`: fit the fusion's likelihood calibration on real non-TUM data.

Fits a ``fusion_jax.FusionCalibration`` (prior temperature and uniform weight; photometric temperature,
outlier weight and frame-dependence discount) by minimising the ground-truth NLL (-log p of the bin
holding the GT depth) of the fused volume and of each input, on keyframes of

- ``../shared/data/hololens/dvmvs_000`` and
- ``../shared/data/7scenes/redkitchen_even500``,

each restricted to the frames the network did not train on (``held_out_frames``: the tail after the
training split recorded in the checkpoint; training frames are left out, because the network is
overconfident-but-right there),

never on TUM. A keyframe every ``--every`` frames is fused with the following ``--following`` frames.
The per-frame SSD volumes and validity are computed once at ``--pixels`` random valid-GT pixels per
keyframe (the parameters only enter after the cost volume), with the shipped network's prior; then Adam
(optax) on log/logit-parameterised values minimises the mean NLL through the very functions
``fj.add_frame`` and ``fj.init_keyframe`` run (``calibrated_prior``,
``calibrated_photometric_log_likelihood``, ``fuse_log_likelihood``), averaged over n = 1..F fused frames.

The last ``--holdout`` fraction of each sequence's keyframes is held out: the report gives their NLL,
coverage and the L1-rel of full-resolution mapper runs (argmax and normal-regularised extraction) before
(the paper's model) and after. Several frame-dependence models are fitted and the one with the lowest
held-out fused NLL, averaged over the sources (each source once, as each gets an equal share of the fit
pixels), is stored under ``fusion_calibration`` in the checkpoint's metadata (atomically).

``--unseen-network CKPT`` adds sources for a scene the shipped network trained on no frame of (as TUM
is for it): another checkpoint of the same lineage on the sequences it never saw, every frame.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import optax

import fusion_jax as fj
from eval.provenance import command_line, provenance
from fusion_jax._calibration import FIELDS
from fusion_jax.data import DataError, atomic_file, load_dvmvs, load_sevenscenes
from fusion_jax.network import CheckpointError, PriorNetwork, load_checkpoint, save_checkpoint

POSITIVE = (
    "prior_temperature",
    "photometric_temperature",
    "frame_weight",
    "frame_discount",
    "warp_weight",
    "parallax_scale",
)
UNIT = ("prior_uniform_weight", "photometric_outlier_weight")
# Which parameters each candidate model fits (the rest stay at the paper's values).
MODELS = {
    "temperatures": ("prior_temperature", "photometric_temperature"),
    "temperatures+mixtures": (
        "prior_temperature",
        "prior_uniform_weight",
        "photometric_temperature",
        "photometric_outlier_weight",
    ),
    "mixtures+constant_frame_weight": (
        "prior_temperature",
        "prior_uniform_weight",
        "photometric_temperature",
        "photometric_outlier_weight",
        "frame_weight",
    ),
    "mixtures+frame_discount": (
        "prior_temperature",
        "prior_uniform_weight",
        "photometric_temperature",
        "photometric_outlier_weight",
        "frame_discount",
    ),
    "mixtures+weight+discount": tuple(f for f in FIELDS if f not in ("warp_weight", "parallax_scale")),
    "mixtures+weight+discount+parallax": tuple(f for f in FIELDS if f != "warp_weight"),  # all but gamma
}


@dataclasses.dataclass
class Samples:
    """Pixels of many keyframes stacked: prior (P, K), ssd, valid and the parallax per bin (F, P, K),
    the GT bin (P,)."""

    prior: np.ndarray
    ssd: np.ndarray
    valid: np.ndarray
    steps: np.ndarray  # fj.epipolar_steps of each frame at the pixels
    gt_bin: np.ndarray
    gt: np.ndarray
    warped: np.ndarray | None = None  # (P, K): the previous keyframe's volume warped here, if any
    pixels: tuple | None = None  # (ys, xs) while collecting; not stored

    @staticmethod
    def concatenate(parts: list[Samples]) -> Samples:
        warped = [p.warped for p in parts]
        return Samples(
            np.concatenate([p.prior for p in parts]),
            np.concatenate([p.ssd for p in parts], axis=1),
            np.concatenate([p.valid for p in parts], axis=1),
            np.concatenate([p.steps for p in parts], axis=1),
            np.concatenate([p.gt_bin for p in parts]),
            np.concatenate([p.gt for p in parts]),
            None if any(w is None for w in warped) else np.concatenate(warped),
        )

    def subset(self, count: int, seed: int = 0) -> Samples:
        n = len(self.gt)
        if count >= n:
            return self
        i = np.sort(np.random.default_rng(seed).choice(n, count, replace=False))
        w = None if self.warped is None else self.warped[i]
        return Samples(
            self.prior[i], self.ssd[:, i], self.valid[:, i], self.steps[:, i], self.gt_bin[i], self.gt[i], w
        )


@functools.partial(jax.jit, static_argnums=5)
def _cost_volume(keyframe, reference, world_from_keyframe, world_from_reference, intrinsics, config):
    """(SSD, valid, parallax per bin) of one frame against the keyframe, as the mapper computes them."""
    se3 = jaxlie.SE3.from_matrix
    rel = fj.relative_pose(se3(world_from_keyframe), se3(world_from_reference))
    ssd, valid = fj.photometric_cost_volume(keyframe, reference, intrinsics, rel, config)
    return ssd, valid, fj.epipolar_steps(intrinsics, rel, config)


@functools.partial(jax.jit, static_argnums=4)
def _warp(probabilities, world_from_old, world_from_new, intrinsics, config):
    se3 = jaxlie.SE3.from_matrix
    old_from_new = fj.relative_pose(se3(world_from_new), se3(world_from_old))
    return fj.warp_distribution(probabilities, intrinsics, old_from_new, config)


def warp_samples(
    frames, start, previous, following, network, config, cal, pixels, rng, scale=None
) -> Samples | None:
    """``keyframe_samples`` of the keyframe at ``start`` plus the warped volume of the keyframe at
    ``previous`` after it fused its ``following`` frames with ``cal`` (as the mapper's keyframe chain).
    With an adaptive ``scale`` model, both keyframes' priors are at their estimated scales."""
    scale = fj.FixedScale() if scale is None else scale
    old = frames[previous]
    state = fj.init_keyframe(
        old.image,
        old.world_from_camera,
        network.predict(old.image, old.intrinsics),
        config,
        calibration=cal,
        scale=scale,
    )
    for f in frames[previous + 1 : previous + 1 + following]:
        state = fj.add_frame(state, f.image, f.world_from_camera, old.intrinsics, config)
    kf = frames[start]
    warped = _warp(state.probabilities, old.world_from_camera, kf.world_from_camera, kf.intrinsics, config)
    prior = network.predict(kf.image, kf.intrinsics)
    probabilities = prior.probabilities
    if scale.adapts:
        estimate, _ = adapted_scale(
            frames, start, following, prior, config, cal, scale, fj.sequence_scale(state)
        )
        probabilities = fj.scale_depth_distribution(probabilities, estimate.factor, config)
    s = keyframe_samples(frames, start, following, probabilities, config, pixels, rng)
    if s is None:
        return None
    ys, xs = s.pixels
    return dataclasses.replace(s, warped=np.asarray(warped)[ys, xs], pixels=None)


def keyframe_samples(frames, start, following, prior_probabilities, config, pixels, rng) -> Samples | None:
    """The prior and each following frame's SSD/validity at ``pixels`` random pixels with valid GT."""
    kf = frames[start]
    ok = (kf.depth > config.min_depth) & (kf.depth <= config.max_depth)
    ys, xs = np.nonzero(ok)
    if len(ys) < pixels:
        return None
    pick = rng.choice(len(ys), pixels, replace=False)
    ys, xs = ys[pick], xs[pick]
    ssds, valids, steps = [], [], []
    for f in frames[start + 1 : start + 1 + following]:
        ssd, valid, step = _cost_volume(
            kf.image, f.image, kf.world_from_camera, f.world_from_camera, kf.intrinsics, config
        )
        ssds.append(np.asarray(ssd)[ys, xs])
        valids.append(np.asarray(valid)[ys, xs])
        steps.append(np.asarray(step)[ys, xs])
    gt = kf.depth[ys, xs]
    return Samples(
        np.asarray(prior_probabilities)[ys, xs],
        np.stack(ssds),
        np.stack(valids),
        np.stack(steps),
        np.asarray(fj.depth_to_bin(gt, config)),
        gt,
        pixels=(ys, xs),
    )


def volumes(cal: fj.FusionCalibration, s, config: fj.FusionConfig):
    """Log-probabilities of the GT bin: prior (P,), photometric-only and fused after each frame (F, P).

    Runs exactly the mapper's arithmetic: init_keyframe's calibrated prior, then per frame n
    fuse_log_likelihood(volume, rho log l_n), with log l_n = calibrated_photometric_log_likelihood(SSD_n,
    valid_n, n) and rho the parallax weight of the volume it fuses into (``FrameLikelihood``)."""
    prior, ssd, valid, steps, gt_bin = s[:5]
    q = fj.calibrated_prior(prior / jnp.sum(prior, -1, keepdims=True), cal, config)
    if len(s) > 5:  # the previous keyframe's warped volume, as init_keyframe(previous=...) fuses it
        q = fj.fuse_warped(q, s[5], cal, config)
    uniform = jnp.full_like(q, 1.0 / config.num_bins)

    def step(carry, inputs):
        fused, photo = carry
        n, ssd_n, valid_n, steps_n = inputs
        log_l = fj.calibrated_photometric_log_likelihood(ssd_n, valid_n, n, cal, config)
        evidence = fj.FrameLikelihood(log_l, steps_n, cal.parallax_scale)
        fused = fj.fuse_log_likelihood(fused, evidence.log_likelihood_for(fused), config)
        photo = fj.fuse_log_likelihood(photo, evidence.log_likelihood_for(photo), config)
        return (fused, photo), (pick(fused, gt_bin), pick(photo, gt_bin))

    frames = jnp.arange(ssd.shape[0])
    _, (fused, photo) = jax.lax.scan(step, (q, uniform), (frames, ssd, valid, steps))
    return pick(q, gt_bin), photo, fused


def pick(p, gt_bin):
    return jnp.log(jnp.maximum(jnp.take_along_axis(p, gt_bin[:, None], axis=-1)[:, 0], 1e-12))


def nll_summary(cal, s: Samples, config) -> dict[str, float]:
    """Held-out NLLs: network, photometric and fused (mean over n = 1..F, and after all F frames)."""
    lp, lph, lf = jax.jit(volumes, static_argnums=2)(cal, _arrays(s), config)
    return {
        "network": float(-jnp.mean(lp)),
        "photometric": float(-jnp.mean(lph)),
        "fused": float(-jnp.mean(lf)),
        "photometric_last": float(-jnp.mean(lph[-1])),
        "fused_last": float(-jnp.mean(lf[-1])),
    }


def _arrays(s: Samples):
    out = tuple(jnp.asarray(x) for x in (s.prior, s.ssd, s.valid, s.steps, s.gt_bin))
    return out + ((jnp.asarray(s.warped),) if s.warped is not None else ())


def _to_raw(cal: fj.FusionCalibration, free) -> dict[str, jax.Array]:
    raw = {}
    for k in free:
        v = jnp.asarray(getattr(cal, k), jnp.float32)
        if k == "frame_discount":
            v = jnp.maximum(v, 0.05)  # start off the boundary beta = 0
        if k == "parallax_scale":
            v = jnp.maximum(v, 0.5)  # start off the boundary s0 = 0 (half a pixel)
        if k in UNIT:
            v = jnp.clip(v, 1e-2, 0.999)  # start off the boundary 0
        raw[k] = jnp.log(v) if k in POSITIVE else jnp.log(v) - jnp.log1p(-v)
    return raw


def _from_raw(raw, base: fj.FusionCalibration) -> fj.FusionCalibration:
    values = {k: getattr(base, k) for k in FIELDS}
    for k, v in raw.items():
        values[k] = jnp.exp(v) if k in POSITIVE else jax.nn.sigmoid(v)
    return fj.FusionCalibration(**values)


def fit_calibration(
    samples: Samples,
    config: fj.FusionConfig,
    free: tuple[str, ...],
    *,
    init: fj.FusionCalibration | None = None,
    steps: int = 300,
    learning_rate: float = 0.1,
    loss_weights: tuple[float, float, float] = (1.0, 1.0, 1.0),
    last_fused_weight: float = 0.0,
    log=None,
) -> tuple[fj.FusionCalibration, list[float]]:
    """Adam (cosine-decayed step) on the log/logit of the ``free`` parameters, minimising
    w_fused NLL(fused) + w_net NLL(prior) + w_photo NLL(photometric-only) + w_last NLL(fused after F)
    (fused and photometric NLL averaged over n = 1..F frames). Returns the fitted calibration and the
    loss history."""
    base = init or fj.FusionCalibration.paper(config)
    data = _arrays(samples)
    wf, wn, wp = loss_weights

    def loss_fn(raw):
        lp, lph, lf = volumes(_from_raw(raw, base), data, config)
        return -(
            wf * jnp.mean(lf) + wn * jnp.mean(lp) + wp * jnp.mean(lph) + last_fused_weight * jnp.mean(lf[-1])
        )

    opt = optax.adam(optax.cosine_decay_schedule(learning_rate, steps, alpha=0.05))
    raw = _to_raw(base, free)
    state = opt.init(raw)

    @jax.jit
    def step(raw, state):
        loss, g = jax.value_and_grad(loss_fn)(raw)
        updates, state = opt.update(g, state)
        return optax.apply_updates(raw, updates), state, loss

    history = []
    for i in range(steps):
        raw, state, loss = step(raw, state)
        history.append(float(loss))
        if log and (i % 50 == 0 or i == steps - 1):
            values = {k: round(v, 4) for k, v in _from_raw(raw, base).to_dict().items()}
            log(f"  step {i:4d} loss {float(loss):.4f} {time.strftime('%H:%M:%S')} " + json.dumps(values))
    return _from_raw(raw, base), history


# Where relative ``training_data`` sources are resolved: ``python -m train`` runs from the repository
# root (``make train``), so the shipped checkpoint records ``../shared/data/...`` relative to it.
REPOSITORY = Path(__file__).resolve().parents[1]
GENERATED_KINDS = ("synthetic", "realistic")  # their ``source`` is a count of generated rooms


def _training_folder(src: dict) -> Path:
    """The folder a ``training_data`` record names: its absolute ``path`` (recorded since it was added),
    else its ``source``, resolved against the repository root when relative (never against the
    current directory: from another one every frame would count as held out)."""
    path = Path(src.get("path") or src["source"])
    return (path if path.is_absolute() else REPOSITORY / path).resolve()


def _training_record(folder, metadata: dict) -> dict | None:
    """The checkpoint's ``training_data`` record of ``folder`` (None: the network never trained on it).
    A DataError when a folder the record names is missing: which frames are held out is then unknown."""
    here = Path(folder).resolve()
    for src in metadata.get("training_data", []):
        if src.get("kind") in GENERATED_KINDS:
            continue
        trained = _training_folder(src)
        if not trained.is_dir():
            raise DataError(
                f"the checkpoint's training_data names {src['source']!r} ({trained}), which is missing: "
                f"cannot tell which frames of {folder} the network trained on"
            )
        if trained == here:
            return src
    return None


def held_out_frames(frames, folder, metadata: dict):
    """The frames of ``folder`` the network never trained on: those after its training split (the
    checkpoint's ``training_data`` records each source's train/val counts), or all of them when the
    network did not train on that folder. Returns (frames, the first frame index)."""
    src = _training_record(folder, metadata)
    if src is None:
        return frames, 0
    start = int(src["train_frames"])
    return frames[start:], start


def trained_on(folder, metadata: dict) -> bool:
    """Whether the checkpoint's ``training_data`` records any frame of ``folder``."""
    return _training_record(folder, metadata) is not None


def load_inputs(args):
    """(checkpoint, its network, the config, the calibration sources) of a calibration command's
    ``checkpoint``, ``--unseen-network``, ``--hololens`` and ``--sevenscenes`` arguments; raises
    CheckpointError, DataError or OSError."""
    ckpt = load_checkpoint(args.checkpoint)
    network = PriorNetwork(ckpt)
    config = fj.FusionConfig()
    network.check_config(config)
    unseen = []
    for path in args.unseen_network:
        other = PriorNetwork(load_checkpoint(path))
        other.check_config(config)
        unseen.append((Path(path).name, other))
    return ckpt, network, config, load_sources(args, config, network, unseen)


def load_sources(args, config, network: PriorNetwork, unseen: list[tuple[str, PriorNetwork]] = ()):
    """(name, frames, network) of each calibration sequence (never TUM): the frames ``network`` did not
    train on, and for each of the ``unseen`` (label, network) pairs every frame of the sequences that
    network never saw at all (an unseen scene, as TUM is for the shipped network)."""
    sources = []
    for folder, reader, label in (
        (args.hololens, load_dvmvs, "hololens/dvmvs_000"),
        (args.sevenscenes, load_sevenscenes, "7scenes/redkitchen"),
    ):
        if not folder:
            continue
        every = reader(folder, config=config).frames
        frames, start = held_out_frames(every, folder, network.metadata)
        sources.append((f"{label} frames {start}-{start + len(frames) - 1}", frames, network))
        for name, other in unseen:
            if not trained_on(folder, other.metadata):
                sources.append((f"{label} frames 0-{len(every) - 1}, {name} (unseen scene)", every, other))
    for name, *_ in sources:
        if "tum" in name.lower():
            raise DataError(f"{name}: TUM sequences are for evaluation only, never for calibration")
    return sources


def mapper_l1(frames, start, following, prior, config, cal, lambda_normal):
    """L1-rel of full-resolution mapper runs on one keyframe: argmax and extracted depth per volume."""
    from eval.metrics import depth_metrics

    kf = frames[start]
    uniform = fj.Prior(fj.uniform_prior(config).probabilities, prior.normals, prior.boundaries)
    states = {
        "network": fj.init_keyframe(kf.image, kf.world_from_camera, prior, config, calibration=cal),
        "photometric": fj.init_keyframe(kf.image, kf.world_from_camera, uniform, config, calibration=cal),
        "fused": fj.init_keyframe(kf.image, kf.world_from_camera, prior, config, calibration=cal),
    }
    for f in frames[start + 1 : start + 1 + following]:
        for name in ("photometric", "fused"):
            states[name] = fj.add_frame(states[name], f.image, f.world_from_camera, kf.intrinsics, config)
    out = {}
    for name, st in states.items():
        init = "expected" if name == "photometric" else "argmax"
        reg = fj.NormalRegulariser.from_prior(st.prior, weight=lambda_normal)
        depth = fj.extract_depth(st.probabilities, kf.intrinsics, config, regulariser=reg, init=init).depth
        out[name] = depth_metrics(np.asarray(depth), kf.depth)["l1_rel"]
        out[name + "_argmax"] = depth_metrics(
            np.asarray(fj.argmax_depth(st.probabilities, config)), kf.depth
        )["l1_rel"]
    return out


STUDY_LAMBDAS = (1e1, 1e2, 1e3, 1e4)


def regulariser_study(frames, start, following, prior, config, cal) -> dict[str, float]:
    """Why TV beats the normal term: L1-rel of the calibrated fused volume extracted with TV, and with
    the normal term on the network's normals and on ground-truth normals (from the GT depth, boundaries
    from its discontinuities), for each lambda in STUDY_LAMBDAS."""
    from eval.metrics import depth_metrics
    from fusion_jax.data import boundaries_from_depth, normals_from_depth

    kf = frames[start]
    state = fj.init_keyframe(kf.image, kf.world_from_camera, prior, config, calibration=cal)
    for f in frames[start + 1 : start + 1 + following]:
        state = fj.add_frame(state, f.image, f.world_from_camera, kf.intrinsics, config)
    normals, ok = normals_from_depth(kf.depth, kf.intrinsics)
    gt_normals = np.where(ok[..., None], normals, np.asarray(prior.normals))  # network's where GT has none
    gt_prior = fj.Prior(prior.probabilities, gt_normals.astype(np.float32), boundaries_from_depth(kf.depth))
    out = {}

    def score(st, reg):
        depth = fj.extract_depth(st.probabilities, kf.intrinsics, config, regulariser=reg).depth
        return depth_metrics(np.asarray(depth), kf.depth)["l1_rel"]

    out["tv"] = score(state, fj.TVRegulariser())
    for lam in STUDY_LAMBDAS:
        out[f"normals_network_{lam:g}"] = score(
            state, fj.NormalRegulariser.from_prior(state.prior, weight=lam)
        )
        out[f"normals_gt_{lam:g}"] = score(state, fj.NormalRegulariser.from_prior(gt_prior, weight=lam))
    # How rough the network's normals are: the mean angle to the GT normals where both exist.
    cos = np.sum(np.asarray(prior.normals) * normals, axis=-1)
    out["normal_angle_deg"] = float(np.degrees(np.mean(np.arccos(np.clip(cos[ok], -1, 1)))))
    return out


def fused_keyframe(frames, start, following, prior, config, likelihood, scale, previous) -> fj.KeyframeState:
    """The keyframe at ``start`` as the mapper fuses it: its ``prior`` with ``likelihood`` and the scale
    model ``scale``, starting from the sequence's belief ``previous`` about the prior's scale (None: the
    model's initial belief), then its ``following`` frames."""
    kf = frames[start]
    state = fj.init_keyframe(
        kf.image, kf.pose, prior, config, calibration=likelihood, scale=scale, scale_sequence=previous
    )
    for f in frames[start + 1 : start + 1 + following]:
        state = fj.add_frame(state, f.image, f.pose, f.intrinsics, config)
    return state


def adapted_scale(frames, start, following, prior, config, likelihood, scale, previous):
    """The keyframe's scale estimate as the mapper makes it (``fused_keyframe``), and the sequence's
    belief after it."""
    state = fused_keyframe(frames, start, following, prior, config, likelihood, scale, previous)
    return state.scale, fj.sequence_scale(state)


def keyframe_starts(frames, every: int, following: int, holdout: float) -> tuple[list[int], int]:
    """A calibration sequence's keyframes: a start every ``every`` frames that has ``following`` frames
    after it, and how many at the tail are held out (the last ``holdout`` fraction, at least one)."""
    starts = list(range(0, len(frames) - following, every))
    return starts, max(1, int(round(holdout * len(starts))))


def _collect(sources, config, args, log, t0, *, likelihood, scale):
    """Sample every keyframe of every source: (fit Samples, held-out Samples, held-out (source, start)),
    with the source name of each fit part. With an adaptive ``scale`` model, each keyframe's prior is
    the network's at the scale its frames estimate (under ``likelihood``, the current calibration), as
    the mapper's volumes will have it: the fit then sees the prior the pipeline fuses."""
    rng = np.random.default_rng(0)
    fit_parts, fit_sources, held_parts, held_index = [], [], [], []
    for name, frames, network in sources:
        starts, n_held = keyframe_starts(frames, args.every, args.following, args.holdout)
        sequence = None  # the sequence's belief about its scale, keyframe to keyframe
        for j, start in enumerate(starts):
            prior = network.predict(frames[start].image, frames[start].intrinsics)
            probabilities = prior.probabilities
            if scale.adapts:
                estimate, sequence = adapted_scale(
                    frames, start, args.following, prior, config, likelihood, scale, sequence
                )
                probabilities = fj.scale_depth_distribution(probabilities, estimate.factor, config)
            s = keyframe_samples(frames, start, args.following, probabilities, config, args.pixels, rng)
            if s is None:
                continue
            s = dataclasses.replace(s, pixels=None)
            if j >= len(starts) - n_held:
                held_parts.append(s)
                held_index.append((name, start))
            else:
                fit_parts.append(s)
                fit_sources.append(name)
        log(f"{name}: {len(starts)} keyframes ({n_held} held out), {time.perf_counter() - t0:.0f} s")
    return fit_parts, fit_sources, held_parts, held_index


def _fit_set(fit_parts, fit_sources, count: int) -> Samples:
    """``count`` fit pixels, an equal share from each source (so a long sequence does not outvote the
    others)."""
    names = list(dict.fromkeys(fit_sources))
    share = count // len(names)
    return Samples.concatenate(
        [
            Samples.concatenate([p for p, n in zip(fit_parts, fit_sources, strict=True) if n == name]).subset(
                share, seed=i
            )
            for i, name in enumerate(names)
        ]
    )


def _save_cache(path: Path, fit_parts, fit_sources, held_parts, held_index):
    arrays = {}
    for tag, parts in (("fit", fit_parts), ("held", held_parts)):
        for i, s in enumerate(parts):
            for f in dataclasses.fields(Samples):
                if f.name != "pixels" and getattr(s, f.name) is not None:
                    arrays[f"{tag}{i}_{f.name}"] = getattr(s, f.name)
    meta = json.dumps(
        {"fit": len(fit_parts), "fit_sources": fit_sources, "held": len(held_parts), "held_index": held_index}
    )
    with atomic_file(path) as tmp:
        np.savez(tmp, meta=np.array(meta), **arrays)


def _load_cache(path: Path):
    z = np.load(path)
    meta = json.loads(str(z["meta"]))

    def parts(tag, n):
        names = [f.name for f in dataclasses.fields(Samples) if f.name != "pixels"]
        return [Samples(**{k: z[f"{tag}{i}_{k}"] for k in names if f"{tag}{i}_{k}" in z}) for i in range(n)]

    return (
        parts("fit", meta["fit"]),
        meta["fit_sources"],
        parts("held", meta["held"]),
        [tuple(x) for x in meta["held_index"]],
    )


def current_metadata(path, ckpt) -> dict:
    """``path``'s metadata when it exists (re-read just before a write), else ``ckpt``'s."""
    try:
        return dict(load_checkpoint(path).metadata)
    except (CheckpointError, OSError):
        return dict(ckpt.metadata)


def fit_warp(args, network, ckpt, sources, config, log, argv=None) -> int:
    """``--warp-only``: keep the checkpoint's fitted calibration and fit its warp weight gamma on
    consecutive keyframe pairs (the previous keyframe fused with its frames, warped into the next)."""
    stored = dict(ckpt.metadata.get("fusion_calibration", {}))
    base = network.fusion_calibration or fj.FusionCalibration.paper(config)
    rng = np.random.default_rng(1)
    fit_parts, fit_sources, held_parts = [], [], []
    t0 = time.perf_counter()
    for name, frames, source_network in sources:
        starts, n_held = keyframe_starts(frames, args.every, args.following, args.holdout)
        for j in range(1, len(starts)):
            s = warp_samples(
                frames,
                starts[j],
                starts[j - 1],
                args.following,
                source_network,
                config,
                base,
                args.pixels,
                rng,
                scale=network.scale_model,
            )
            if s is None:
                continue
            if j >= len(starts) - n_held:
                held_parts.append(s)
            else:
                fit_parts.append(s)
                fit_sources.append(name)
        log(f"{name}: {len(starts) - 1} keyframe pairs, {time.perf_counter() - t0:.0f} s")
    fit = _fit_set(fit_parts, fit_sources, args.fit_pixels)
    held = Samples.concatenate(held_parts)
    fitted, history = fit_calibration(
        fit, config, ("warp_weight",), init=base, steps=args.steps, loss_weights=(1.0, 0.0, 0.0), log=log
    )
    no_warp = dataclasses.replace(held, warped=None)
    result = {
        "warp_weight": float(fitted.warp_weight),
        "fit_loss": [history[0], history[-1]],
        "heldout_nll_without_warping": nll_summary(base, no_warp, config),
        "heldout_nll_warp_weight_1": nll_summary(base, held, config),
        "heldout_nll_fitted": nll_summary(fitted, held, config),
        "keyframe_pairs": {"fit": len(fit_parts), "heldout": len(held_parts)},
        "wall_time_s": time.perf_counter() - t0,
    }
    log(json.dumps(result, indent=1))
    if args.report:  # results/calibration_warp.json
        record = {**provenance(command_line("train.calibrate_fusion", argv)), **result}
        Path(args.report).write_text(json.dumps(record, indent=1) + "\n")
    if not args.dry_run:
        stored.update(warp_weight=result["warp_weight"], warp_fit=result)
        # The checkpoint's metadata as it is now (another fit, e.g. train.calibrate_scale, may have
        # written its own key since this one was loaded): only the warp weight changes.
        meta = dict(current_metadata(args.out or args.checkpoint, ckpt), fusion_calibration=stored)
        out = save_checkpoint(args.out or args.checkpoint, jax.tree.map(np.asarray, ckpt.variables), meta)
        result["checkpoint"] = str(out)
    print(json.dumps(result, indent=1))
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m train.calibrate_fusion", description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("--out", default=None, help="write here instead of updating the checkpoint in place")
    p.add_argument("--hololens", default="../shared/data/hololens/dvmvs_000")
    p.add_argument("--sevenscenes", default="../shared/data/7scenes/redkitchen_even500")
    p.add_argument("--every", type=int, default=10, help="a keyframe every N frames")
    p.add_argument("--following", type=int, default=9, help="reference frames fused into each keyframe")
    p.add_argument("--pixels", type=int, default=1500, help="sampled pixels per keyframe")
    p.add_argument("--fit-pixels", type=int, default=30000, help="pixels the optimiser sees (a subset)")
    p.add_argument("--holdout", type=float, default=0.3, help="held-out tail of each sequence's keyframes")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--models", default=",".join(MODELS), help="candidate models, comma-separated")
    p.add_argument("--no-l1", action="store_true", help="skip the full-resolution L1-rel check")
    p.add_argument(
        "--regulariser-study", action="store_true", help="TV vs the normal term (network / GT normals)"
    )
    p.add_argument("--report", default=None, help="also write the JSON report here")
    p.add_argument("--cache", default=None, help="an .npz for the sampled SSD volumes (reused when present)")
    p.add_argument(
        "--warp-only", action="store_true", help="fit only the warp weight of the stored calibration"
    )
    p.add_argument("--dry-run", action="store_true", help="fit and report, but do not write the checkpoint")
    p.add_argument(
        "--unseen-network",
        action="append",
        default=[],
        metavar="CKPT",
        help="another checkpoint of the lineage: its priors on the sequences it never trained on join the "
        "fit as unseen-scene sources (repeatable)",
    )
    args = p.parse_args(argv)

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    try:
        ckpt, network, config, sources = load_inputs(args)
    except (CheckpointError, DataError, OSError) as e:
        print(f"python -m train.calibrate_fusion: error: {e}", file=sys.stderr)
        return 2
    if args.warp_only:
        return fit_warp(args, network, ckpt, sources, config, log, argv)
    lambda_normal = float(ckpt.metadata.get("lambda_normal", fj.NormalRegulariser.paper_weight))
    cache = Path(args.cache) if args.cache else None
    if cache is not None and cache.is_file():  # resume: the SSD samples are the slow part
        fit_parts, fit_sources, held_parts, held_index = _load_cache(cache)
        log(f"samples from {cache}")
    else:
        fit_parts, fit_sources, held_parts, held_index = _collect(
            sources, config, args, log, t0, likelihood=network.likelihood, scale=network.scale_model
        )
        if cache is not None:
            _save_cache(cache, fit_parts, fit_sources, held_parts, held_index)
    source_of = {name: (frames, net) for name, frames, net in sources}
    held_keyframes = [(n, *source_of[n], start) for n, start in held_index]
    held = Samples.concatenate(held_parts)
    held_by_source = {
        name: Samples.concatenate([p for p, (n, _) in zip(held_parts, held_index, strict=True) if n == name])
        for name in dict.fromkeys(n for n, _ in held_index)
    }
    fit = _fit_set(fit_parts, fit_sources, args.fit_pixels)
    log(
        f"fit pixels {len(fit.gt)} (equal shares of {len(set(fit_sources))} sources), held-out {len(held.gt)}"
    )

    def scores(cal):
        out = nll_summary(cal, held, config)
        out["per_source"] = {n: nll_summary(cal, h, config) for n, h in held_by_source.items()}
        return out

    paper = fj.FusionCalibration.paper(config)
    report = {"paper": {"values": paper.to_dict(), "heldout_nll": scores(paper)}}
    log("paper: " + json.dumps(report["paper"]["heldout_nll"]))
    for model in args.models.split(","):
        log(f"fitting {model}")
        cal, history = fit_calibration(fit, config, MODELS[model], steps=args.steps, log=log)
        report[model] = {
            "values": cal.to_dict(),
            "fit_loss": [history[0], history[-1]],
            "fit_nll": nll_summary(cal, fit, config),
            "heldout_nll": scores(cal),
        }
        log(f"{model}: held-out " + json.dumps(report[model]["heldout_nll"]))
    candidates = [m for m in report if m != "paper"]

    def balanced(m):  # each source counts once, as in the fit (not by how many keyframes it has)
        return float(np.mean([r["fused"] for r in report[m]["heldout_nll"]["per_source"].values()]))

    for m in report:
        report[m]["heldout_nll"]["fused_source_mean"] = balanced(m)
    best = min(candidates, key=balanced)
    chosen = fj.FusionCalibration.from_dict(report[best]["values"])
    log(f"chosen: {best} " + json.dumps(chosen.to_dict()))
    if not args.no_l1:
        rows = {"paper": [], best: []}
        for _name, frames, net, start in held_keyframes:
            prior = net.predict(frames[start].image, frames[start].intrinsics)
            rows["paper"].append(
                mapper_l1(frames, start, args.following, prior, config, fj.PaperLikelihood(), lambda_normal)
            )
            rows[best].append(mapper_l1(frames, start, args.following, prior, config, chosen, lambda_normal))
        for m, r in rows.items():
            report[m]["heldout_l1_rel"] = {k: float(np.mean([x[k] for x in r])) for k in r[0]}
            per_source = {}
            for (name, *_), x in zip(held_keyframes, r, strict=True):
                per_source.setdefault(name, []).append(x["fused"])
            report[m]["heldout_fused_l1_rel_per_source"] = {
                k: float(np.mean(v)) for k, v in per_source.items()
            }
            log(f"{m}: held-out L1-rel " + json.dumps(report[m]["heldout_l1_rel"]))
    if args.regulariser_study:
        rows = [
            regulariser_study(
                frames,
                start,
                args.following,
                net.predict(frames[start].image, frames[start].intrinsics),
                config,
                chosen,
            )
            for _name, frames, net, start in held_keyframes
        ]
        report["regulariser_study"] = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
        log("regulariser study (held-out, calibrated fused): " + json.dumps(report["regulariser_study"]))
    summary = {
        "model": best,
        "values": chosen.to_dict(),
        "sources": [n for n, *_ in sources],
        "keyframes": {"fit": len(fit_parts), "heldout": len(held_parts)},
        "every": args.every,
        "following": args.following,
        "pixels_per_keyframe": args.pixels,
        "fit_pixels": len(fit.gt),
        "steps": args.steps,
        "candidates": report,
        "wall_time_s": time.perf_counter() - t0,
    }
    if args.report:
        record = {**provenance(command_line("train.calibrate_fusion", argv)), **summary}
        Path(args.report).write_text(json.dumps(record, indent=1) + "\n")
    if not args.dry_run:
        meta = dict(ckpt.metadata, fusion_calibration=dict(chosen.to_dict(), model=best, fit=summary))
        out = save_checkpoint(args.out or args.checkpoint, jax.tree.map(np.asarray, ckpt.variables), meta)
        summary["checkpoint"] = str(out)
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

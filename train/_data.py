"""Training data: sources (7-Scenes, DeepVideoMVS folders such as the HoloLens one, ScanNet, synthetic),
targets, augmentation and a prefetching loader.

Every batch is a pure function of (seed, step), and each of its examples of (seed, step, row): the
example's own RNG picks its source by weight, a frame uniformly within it, and its augmentation (zoom
crop, flip, colour jitter, blur). So ``--resume`` continues with exactly the batches an uninterrupted
run would have seen, and under ``jax.distributed`` each process builds only its own rows of the global
batch (``BatchSampler(rows=...)``), the same rows a single process would build.

**Canonical focal length.** The sources come from cameras of different focal lengths (at 256 px width:
TUM 207 px, 7-Scenes 234, HoloLens 264), and a single image only fixes depth up to that focal length:
an object of size S at depth Z spans f S / Z pixels. So with ``canonical_focal`` f_c set, every depth
target is expressed for a camera of focal length f_c: d_c = d f_c / f_x, where f_x includes the zoom of
the crop augmentation (a crop zoomed by s is the view of a camera with focal s f_x). At inference
``PriorNetwork.predict(image, intrinsics)`` maps the distribution back with d = d_c f_x / f_c.
"""

from __future__ import annotations

import collections
import dataclasses
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from fusion_jax import FusionConfig, depth_to_bin
from fusion_jax.data import (
    DEFAULT_EVAL_SEED,
    DataError,
    Sequence,
    atomic_file,
    boundaries_from_depth,
    load_dvmvs,
    load_scannet,
    load_sevenscenes,
    load_tum,
    normals_from_depth,
    write_synthetic_sequence,
)

KINDS = ("7scenes", "dvmvs", "scannet", "synthetic", "realistic")
# Realistic synthetic rooms use their own seeds, so they are other rooms than the plain synthetic ones.
REALISTIC_FIRST_SEED = 101
PHOTO_STRIDE = 10  # every 10th real training frame becomes a texture photo of the realistic rooms
DEFAULT_SYNTHETIC_DIR = Path.home() / ".cache" / "fusion_jax" / "synthetic"


@dataclasses.dataclass(frozen=True)
class SourceSpec:
    """One ``--data KIND:ARG[:WEIGHT]`` entry. ARG is a folder (7scenes, dvmvs, scannet) or a count
    (synthetic; realistic: synthetic rooms textured with the run's real training frames, with lights,
    camera noise and Kinect-like depth holes)."""

    kind: str
    arg: str
    weight: float = 1.0

    @staticmethod
    def parse(text: str) -> SourceSpec:
        kind, sep, rest = text.partition(":")
        if kind not in KINDS or not sep or not rest:
            raise ValueError(f"--data {text!r}: expected KIND:ARG[:WEIGHT] with KIND in {', '.join(KINDS)}")
        arg, weight = rest, 1.0
        head, sep2, tail = rest.rpartition(":")
        if sep2:
            try:
                weight = float(tail)
                arg = head
            except ValueError:
                pass
        if not weight > 0:
            raise ValueError(f"--data {text!r}: weight must be > 0")
        if kind in ("synthetic", "realistic") and not (arg.isdigit() and int(arg) > 0):
            raise ValueError(f"--data {text!r}: {kind} takes a number of sequences, e.g. {kind}:8:0.5")
        return SourceSpec(kind, arg, weight)


@dataclasses.dataclass
class FrameSet:
    """Stacked training arrays of many frames (images uint8 to save memory)."""

    images: np.ndarray  # (N, H, W, 3) uint8
    depths: np.ndarray  # (N, H, W) float32, 0 = missing
    normals: np.ndarray  # (N, H, W, 3) float16, 0 = missing
    boundaries: np.ndarray  # (N, H, W) float16 in [0, 1]
    focals: np.ndarray  # (N,) float32 fx in pixels at this resolution
    names: list[str]

    def __len__(self) -> int:
        return len(self.names)

    @staticmethod
    def from_sequences(seqs: list[Sequence], config: FusionConfig) -> FrameSet:
        imgs, deps, nors, bnds, focals, names = [], [], [], [], [], []
        for seq in seqs:
            for f in seq.frames:
                if f.image.shape[:2] != config.shape:
                    raise DataError(
                        f"{seq.name}/{f.name}: image is {f.image.shape[:2]}, config wants {config.shape}"
                    )
                depth = np.asarray(f.depth, np.float32)
                if f.normals is not None:
                    n = np.asarray(f.normals, np.float32)
                else:
                    n, ok = normals_from_depth(depth, f.intrinsics)
                    n = np.where(ok[..., None], n, 0.0)
                b = f.boundaries if f.boundaries is not None else boundaries_from_depth(depth)
                imgs.append(np.clip(np.round(np.asarray(f.image) * 255.0), 0, 255).astype(np.uint8))
                deps.append(depth)
                nors.append(n.astype(np.float16))
                bnds.append(np.asarray(b, np.float16))
                focals.append(float(f.intrinsics.fx))
                names.append(f"{seq.name}/{f.name}")
        if not names:
            return FrameSet(*(np.zeros((0,)) for _ in range(5)), names=[])
        return FrameSet(
            np.stack(imgs),
            np.stack(deps),
            np.stack(nors),
            np.stack(bnds),
            np.asarray(focals, np.float32),
            names,
        )


@dataclasses.dataclass
class Source:
    spec: SourceSpec
    train: FrameSet
    val: FrameSet


def _split(seq: Sequence, val_fraction: float) -> tuple[Sequence, Sequence]:
    """Hold out the last ``val_fraction`` of a sequence (at least one frame when it has >= 2)."""
    n = len(seq.frames)
    nv = int(round(n * val_fraction))
    nv = max(nv, 1) if n >= 2 and val_fraction > 0 else nv
    return (Sequence(seq.name, seq.frames[: n - nv]), Sequence(seq.name, seq.frames[n - nv :]))


def synthetic_seeds(count: int, first: int = 1) -> list[int]:
    """Seeds first, first + 1, ... skipping DEFAULT_EVAL_SEED (the evaluation scene is never trained on)."""
    seeds, s = [], first
    while len(seeds) < count:
        if s != DEFAULT_EVAL_SEED:
            seeds.append(s)
        s += 1
    return seeds


def load_source(
    spec: SourceSpec,
    config: FusionConfig,
    *,
    val_fraction: float = 0.1,
    synthetic_dir: Path = DEFAULT_SYNTHETIC_DIR,
    synthetic_frames: int = 30,
    max_frames: int | None = None,
    photos: list[Path] | None = None,
) -> Source:
    """Read one source into train/val FrameSets; DataError (one line naming the folder) if unusable.
    A realistic source needs ``photos`` (see ``write_photos``)."""
    seqs: list[Sequence] = []
    if spec.kind in ("synthetic", "realistic"):
        realistic = spec.kind == "realistic"
        if realistic and not photos:
            raise DataError(
                f"--data {spec.kind}:{spec.arg}: needs real training frames as photos (add a folder)"
            )
        first = REALISTIC_FIRST_SEED if realistic else 1
        for seed in synthetic_seeds(int(spec.arg), first):
            assert seed != DEFAULT_EVAL_SEED
            tag = "_realistic" if realistic else ""
            folder = write_synthetic_sequence(
                Path(synthetic_dir)
                / f"seed{seed:04d}_{config.width}x{config.height}_{synthetic_frames}{tag}",
                seed=seed,
                num_frames=synthetic_frames,
                width=config.width,
                height=config.height,
                photos=photos if realistic else None,
                realistic=realistic,
            )
            seqs.append(load_tum(folder, config=config, max_frames=max_frames))
    else:
        path = Path(spec.arg)
        if "tum" in path.parts or path.name.startswith("rgbd_dataset_"):
            raise DataError(f"{path}: TUM sequences are for evaluation only, never for training")
        reader = {"7scenes": load_sevenscenes, "dvmvs": load_dvmvs, "scannet": load_scannet}[spec.kind]
        seqs.append(reader(path, config=config, max_frames=max_frames))
    splits = [_split(s, val_fraction) for s in seqs]
    train = FrameSet.from_sequences([a for a, _ in splits], config)
    val = FrameSet.from_sequences([b for _, b in splits], config)
    if len(train) == 0:
        raise DataError(f"{spec.arg}: no usable training frames ({spec.kind})")
    return Source(spec, train, val)


def write_photos(sources: list[Source], folder: Path) -> list[Path]:
    """Every PHOTO_STRIDE-th *training* frame of the real sources as a PNG in ``folder``: the textures of
    the realistic rooms. Held-out frames never become textures, so validation stays unseen."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for s in sources:
        if s.spec.kind in ("synthetic", "realistic"):
            continue
        for i in range(0, len(s.train), PHOTO_STRIDE):
            path = folder / (s.train.names[i].replace("/", "__") + ".png")
            if not path.is_file():
                with atomic_file(path) as tmp:
                    cv2.imwrite(str(tmp), s.train.images[i][..., ::-1])
            paths.append(path)
    return paths


def mean_bin_histogram(sources: list[Source], config: FusionConfig) -> np.ndarray:
    """Mean over training frames (weighted like the sampler) of each frame's valid-depth bin histogram."""
    total = np.zeros(config.num_bins, np.float64)
    wsum = sum(s.spec.weight for s in sources)
    for s in sources:
        h = np.zeros(config.num_bins, np.float64)
        for d in s.train.depths:
            valid = d > 0
            if valid.any():
                bins = np.asarray(depth_to_bin(d, config))[valid]  # whole map: one shape, one compile
                h += np.bincount(bins, minlength=config.num_bins) / valid.sum()
        total += (s.spec.weight / wsum) * h / max(len(s.train), 1)
    return (total / max(total.sum(), 1e-12)).astype(np.float32)


def _jitter(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Brightness, contrast, saturation and per-channel gain jitter; stays in [0, 1]."""
    b, c, s = rng.uniform(0.8, 1.2, 3)
    gain = rng.uniform(0.95, 1.05, 3).astype(np.float32)
    grey = img.mean(axis=-1, keepdims=True)
    img = grey + s * (img - grey)
    img = (img - img.mean()) * c + img.mean()
    return np.clip(img * b * gain, 0.0, 1.0)


def _zoom(image, depth, normals, boundaries, scale: float, rng: np.random.Generator):
    """Crop a random window of 1/scale the size and resize it back: the view of a camera with focal
    length scale x f (same centre of projection). Depth values are unchanged (the caller rescales them
    for the canonical focal); normals stay as they are (the rays tilt by at most a few degrees)."""
    h, w = depth.shape
    ch, cw = int(round(h / scale)), int(round(w / scale))
    y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
    win = (slice(y0, y0 + ch), slice(x0, x0 + cw))

    def resize(a, interp):
        return cv2.resize(np.ascontiguousarray(a[win]), (w, h), interpolation=interp)

    # Nearest for the targets: interpolating depth across an occlusion would invent surfaces.
    return (
        resize(image, cv2.INTER_LINEAR),
        resize(depth, cv2.INTER_NEAREST),
        resize(normals, cv2.INTER_NEAREST),
        resize(boundaries, cv2.INTER_NEAREST),
    )


@dataclasses.dataclass(frozen=True)
class Augmentation:
    """What one training example gets: drawn by ``draw`` from the step's RNG."""

    flip: bool = False
    jitter: bool = False
    zoom: float = 1.0  # >= 1: crop and resize (a longer focal length)
    blur_sigma: float = 0.0  # Gaussian blur of the image (defocus, motion), pixels

    @staticmethod
    def draw(rng: np.random.Generator) -> Augmentation:
        flip = bool(rng.random() < 0.5)
        zoom = float(rng.uniform(1.0, 1.35)) if rng.random() < 0.5 else 1.0
        blur = float(rng.uniform(0.4, 1.4)) if rng.random() < 0.25 else 0.0
        return Augmentation(flip=flip, jitter=True, zoom=zoom, blur_sigma=blur)


def augment(image, depth, normals, boundaries, rng: np.random.Generator, aug: Augmentation):
    """Apply ``aug``: zoom crop, horizontal flip (normals' x negated: the mirrored camera sees the mirrored
    surface), colour jitter, blur. Returns the four arrays; the caller accounts for ``aug.zoom`` in the
    focal length."""
    if aug.zoom > 1.0:
        image, depth, normals, boundaries = _zoom(image, depth, normals, boundaries, aug.zoom, rng)
    if aug.flip:
        image, depth, boundaries = image[:, ::-1], depth[:, ::-1], boundaries[:, ::-1]
        normals = normals[:, ::-1] * np.array([-1.0, 1.0, 1.0], normals.dtype)
    if aug.jitter:
        image = _jitter(image, rng)
    if aug.blur_sigma > 0.0:
        image = cv2.GaussianBlur(np.ascontiguousarray(image), (0, 0), aug.blur_sigma)
    return image, depth, normals, boundaries


def canonical_depth(depth: np.ndarray, focal: float, canonical_focal: float | None) -> np.ndarray:
    """Depth as a camera of focal length ``canonical_focal`` would see the same image: d f_c / f (0 stays 0).
    None: unchanged (a network trained without a canonical focal)."""
    if canonical_focal is None:
        return depth
    return (depth * np.float32(canonical_focal / focal)).astype(np.float32)


def _example(fs: FrameSet, i: int):
    return (
        fs.images[i].astype(np.float32) / 255.0,
        fs.depths[i],
        fs.normals[i].astype(np.float32),
        fs.boundaries[i].astype(np.float32),
    )


def _stack(examples) -> dict[str, np.ndarray]:
    im, de, no, bo = zip(*examples, strict=True)
    return {
        "image": np.ascontiguousarray(np.stack(im), np.float32),
        "depth": np.ascontiguousarray(np.stack(de), np.float32),
        "normals": np.ascontiguousarray(np.stack(no), np.float32),
        "boundaries": np.ascontiguousarray(np.stack(bo), np.float32),
    }


class BatchSampler:
    """Deterministic training batches: ``batch(step)`` depends only on (seed, step).

    ``rows``: the rows of each global batch of ``batch_size`` that this process builds (a process's
    share under ``jax.distributed``, ``Trainer.local_rows``); default all of them.
    """

    def __init__(
        self,
        sources: list[Source],
        batch_size: int,
        seed: int,
        *,
        augment: bool = True,
        canonical_focal: float | None = None,
        rows: slice = slice(None),
    ):
        self.sources = sources
        self.batch_size = batch_size
        self.seed = seed
        self.augment = augment
        self.canonical_focal = canonical_focal
        self.rows = range(batch_size)[rows]
        w = np.array([s.spec.weight for s in sources], np.float64)
        self.p = w / w.sum()

    @property
    def num_train_frames(self) -> int:
        return sum(len(s.train) for s in self.sources)

    def batch(self, step: int) -> dict[str, np.ndarray]:
        examples = []
        for row in self.rows:
            # One stream per example: a row is the same whichever process builds it.
            rng = np.random.default_rng([self.seed, step, row])
            src = self.sources[int(rng.choice(len(self.sources), p=self.p))]
            i = int(rng.integers(len(src.train)))
            aug = Augmentation.draw(rng) if self.augment else Augmentation()
            image, depth, normals, boundaries = augment(*_example(src.train, i), rng, aug)
            depth = canonical_depth(depth, float(src.train.focals[i]) * aug.zoom, self.canonical_focal)
            examples.append((image, depth, normals, boundaries))
        return _stack(examples)


def validation_batches(
    sources: list[Source], batch_size: int, canonical_focal: float | None = None, rows: slice = slice(None)
):
    """Held-out frames in fixed order, in batches padded to batch_size; yields (batch, n_real), the batch
    holding only ``rows`` of the padded global batch (see ``BatchSampler``). Depth is canonical (see the
    module docstring) when ``canonical_focal`` is set, as in training."""

    def example(s, i):
        image, depth, normals, boundaries = _example(s.val, i)
        return image, canonical_depth(depth, float(s.val.focals[i]), canonical_focal), normals, boundaries

    items = [(s, i) for s in sources for i in range(len(s.val))]
    for k in range(0, len(items), batch_size):
        chunk = items[k : k + batch_size]
        n = len(chunk)
        chunk = chunk + [chunk[-1]] * (batch_size - n)
        yield _stack([example(s, i) for s, i in chunk[rows]]), n


class Prefetcher:
    """Builds the batches of steps start, start+1, ... on worker threads, ``depth`` steps ahead."""

    def __init__(self, sampler: BatchSampler, start: int, stop: int, depth: int = 4, workers: int = 2):
        self.sampler, self.next_step, self.stop = sampler, start, stop
        self.pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="batch")
        self.queue: collections.deque = collections.deque()
        for _ in range(depth):
            self._submit()

    def _submit(self):
        if self.next_step < self.stop:
            self.queue.append((self.next_step, self.pool.submit(self.sampler.batch, self.next_step)))
            self.next_step += 1

    def __iter__(self):
        return self

    def __next__(self) -> tuple[int, dict[str, np.ndarray]]:
        if not self.queue:
            self.close()
            raise StopIteration
        step, fut = self.queue.popleft()
        self._submit()
        return step, fut.result()

    def close(self):
        self.pool.shutdown(wait=False, cancel_futures=True)

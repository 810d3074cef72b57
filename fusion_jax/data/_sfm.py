"""Poses from the images alone: pycolmap's structure from motion on the CPU.

``run_sfm(image_dir, work_dir)``: SIFT features (``pycolmap.extract_features``), matching
(``match_sequential`` for video-like input, ``match_exhaustive`` for a small photo set: every pair of at
most ``EXHAUSTIVE_MAX`` images), incremental mapping (``pycolmap.incremental_mapping``); the model that
registered the most images is returned (its folder holds COLMAP's binary files). Units are COLMAP's:
arbitrary, the same for every pose of the model.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from ._colmap import quiet_colmap
from ._frame import DataError

MATCHING = ("auto", "sequential", "exhaustive")
CAMERA_MODES = ("auto", "single", "per-image")
EXHAUSTIVE_MAX = 60  # images: beyond this, auto matching is sequential (exhaustive grows as N^2)
SEQUENTIAL_OVERLAP = 10  # each image is matched with its 10 successors
MIN_REGISTERED = 3


def resolve_matching(matching: str, n: int, video: bool) -> str:
    """``auto``: sequential for a video or more than EXHAUSTIVE_MAX images, exhaustive otherwise."""
    if matching not in MATCHING:
        raise DataError(f"unknown matching {matching!r}; known: {', '.join(MATCHING)}")
    if matching != "auto":
        return matching
    return "sequential" if video or n > EXHAUSTIVE_MAX else "exhaustive"


def run_sfm(
    image_dir: str | Path,
    names: list[str],
    work_dir: str | Path,
    *,
    matching: str = "exhaustive",
    camera_mode: str = "auto",
) -> tuple[Path, int]:
    """(the folder of the largest model, images registered) of ``names`` (relative to ``image_dir``).

    ``camera_mode``: ``single`` (one camera for all images: video), ``per-image`` (one each) or ``auto``
    (COLMAP's: images of one size and EXIF share one). Fewer than MIN_REGISTERED registered images is a
    DataError."""
    import pycolmap

    if camera_mode not in CAMERA_MODES:
        raise DataError(f"unknown camera mode {camera_mode!r}; known: {', '.join(CAMERA_MODES)}")
    if matching not in MATCHING[1:]:
        raise DataError(f"unknown matching {matching!r}; known: {', '.join(MATCHING[1:])}")
    if len(names) < MIN_REGISTERED:
        raise DataError(
            f"{image_dir}: structure from motion needs at least {MIN_REGISTERED} images, got {len(names)}"
        )
    quiet_colmap()
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    database = work / "database.db"
    database.unlink(missing_ok=True)
    mode = {"auto": pycolmap.CameraMode.AUTO, "single": pycolmap.CameraMode.SINGLE}.get(
        camera_mode, pycolmap.CameraMode.PER_IMAGE
    )
    device = pycolmap.Device.cpu
    pycolmap.extract_features(database, image_dir, image_names=list(names), camera_mode=mode, device=device)
    # The two-view verification's RANSAC draws a new seed on every run by default (random_seed -1): the
    # inliers of each pair, hence the model, then differ from run to run (on 8 photos, once in a while a
    # model whose pairs share no well-triangulated point). A fixed seed gives the same matches each run.
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = 0
    if matching == "sequential":
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = SEQUENTIAL_OVERLAP
        pairing.loop_detection = False  # needs a vocabulary tree file, which would be downloaded
        pycolmap.match_sequential(
            database, pairing_options=pairing, verification_options=verification, device=device
        )
    else:
        pycolmap.match_exhaustive(database, verification_options=verification, device=device)
    sparse = work / "sparse"
    shutil.rmtree(sparse, ignore_errors=True)
    sparse.mkdir()
    options = pycolmap.IncrementalPipelineOptions()
    options.random_seed = 0  # COLMAP's RANSAC and initial pair: the same model on every run
    models = pycolmap.incremental_mapping(database, image_dir, sparse, options)
    if not models:
        raise DataError(
            f"{image_dir}: structure from motion registered no images of {len(names)} "
            f"(too little texture or overlap); give --poses"
        )
    best = max(models, key=lambda k: models[k].num_reg_images())
    registered = models[best].num_reg_images()
    if registered < MIN_REGISTERED:
        raise DataError(
            f"{image_dir}: structure from motion registered only {registered} of {len(names)} images "
            f"(need {MIN_REGISTERED}); give --poses, or images with more overlap"
        )
    return sparse / str(best), registered

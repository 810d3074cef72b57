"""The single-file checkpoint format of the shipped prior network.

One msgpack file (``flax.serialization``) holding
``{"format": "fusion_jax.prior_net", "version": 1, "metadata": <JSON text>,
"variables": {"params", "batch_stats"}}``.
The metadata records the architecture (backbone, num_bins, bottleneck/decoder widths), the depth
range and resolution, the training data and steps, the training set's mean bin histogram (for
``constant_prior``) and validation metrics. Written atomically (temp file + rename).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
from pathlib import Path

import flax.serialization
import jax
import numpy as np

from ..data._atomic import atomic_file

FORMAT = "fusion_jax.prior_net"
VERSION = 1
ARCH_KEYS = ("backbone", "num_bins", "bottleneck_features", "decoder_features")


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; one line naming the file and what is wrong."""


@dataclasses.dataclass(frozen=True)
class Checkpoint:
    """What a checkpoint file holds: flax variables and the metadata dict."""

    variables: dict
    metadata: dict

    @property
    def architecture(self) -> dict:
        return {k: self.metadata[k] for k in ARCH_KEYS}


def _to_numpy(tree):
    return jax.tree.map(lambda a: np.asarray(a), tree)


def save_checkpoint(path: str | os.PathLike, variables: dict, metadata: dict) -> Path:
    """Write ``{params, batch_stats}`` and ``metadata`` (with the ARCH_KEYS) to one file atomically."""
    missing = [k for k in ARCH_KEYS if k not in metadata]
    if missing:
        raise ValueError(f"checkpoint metadata lacks {', '.join(missing)}")
    meta = dict(metadata)
    meta["decoder_features"] = list(meta["decoder_features"])
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "metadata": json.dumps(meta, sort_keys=True),
        "variables": {
            "params": _to_numpy(variables["params"]),
            "batch_stats": _to_numpy(variables["batch_stats"]),
        },
    }
    data = flax.serialization.msgpack_serialize(payload)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(path) as tmp, open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    return path


def _shapes(tree, prefix=()):
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(_shapes(v, (*prefix, k)))
        else:
            out["/".join((*prefix, k))] = tuple(v.shape) if hasattr(v, "shape") else tuple(np.shape(v))
    return out


def load_checkpoint(path: str | os.PathLike, *, expected: dict | None = None) -> Checkpoint:
    """Read a checkpoint; ``expected`` (e.g. {"backbone": "efficientnet_lite0"}) must match its metadata.

    Raises CheckpointError (a ValueError) for a missing, truncated/corrupt or foreign file, another
    architecture than ``expected``, or parameters whose shapes do not fit the recorded architecture.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    raw = path.read_bytes()
    try:
        payload = flax.serialization.msgpack_restore(raw)
    except Exception as e:  # msgpack raises several types for truncated data
        raise CheckpointError(f"checkpoint {path} is truncated or corrupt ({type(e).__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a fusion_jax prior-network checkpoint")
    if payload.get("version") != VERSION:
        raise CheckpointError(
            f"{path}: checkpoint version {payload.get('version')}, this code reads {VERSION}"
        )
    try:
        meta = json.loads(payload["metadata"])
        variables = payload["variables"]
        variables = {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}
        for k in ARCH_KEYS:
            meta[k]  # noqa: B018
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: metadata or variables incomplete ({e})") from None
    meta["decoder_features"] = tuple(meta["decoder_features"])
    for k, want in (expected or {}).items():
        have = meta.get(k)
        if isinstance(want, list | tuple):
            want, have = tuple(want), tuple(have) if isinstance(have, list | tuple) else have
        if have != want:
            raise CheckpointError(f"{path}: {k} {have} in file, {want} expected")
    _check_shapes(path, meta, variables)
    return Checkpoint(variables=variables, metadata=meta)


# The parameter shapes of known architectures (``architecture_key``), written by
# ``python -m train.architecture_shapes``: tracing ``model.init`` for them takes 1.5-3.6 s of every
# process that loads the shipped checkpoint (a fresh ``fusion-jax`` or ``python -m eval``), for a table
# that changes only with the model's code. The key holds a digest of that code (``MODEL_SOURCES``), so an
# edited model is traced, never checked against a stale entry; a test traces every entry again.
SHAPES_TABLE = Path(__file__).resolve().parent.parent / "assets" / "architecture_shapes.json"
MODEL_SOURCES = ("_model.py", "_efficientnet.py", "_resnet.py", "_layers.py")


@functools.cache
def _model_digest() -> str:
    here = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for name in MODEL_SOURCES:
        digest.update((here / name).read_bytes())
    return digest.hexdigest()[:16]


def architecture_key(
    backbone: str, num_bins: int, bottleneck: int, decoder: tuple[int, ...], h: int, w: int
) -> str:
    """The table's key of one architecture at one input size, for the model code as it is now."""
    layers = ",".join(map(str, decoder))
    return f"{backbone} K={num_bins} bottleneck={bottleneck} decoder={layers} {h}x{w} code={_model_digest()}"


@functools.cache
def _shapes_table() -> dict[str, dict[str, dict[str, tuple[int, ...]]]]:
    try:
        raw = json.loads(SHAPES_TABLE.read_text())
    except (OSError, ValueError):  # no table (or a broken one): every architecture is traced
        return {}
    return {
        key: {coll: {k: tuple(v) for k, v in shapes.items()} for coll, shapes in entry.items()}
        for key, entry in raw.items()
    }


def traced_architecture_shapes(
    backbone: str, num_bins: int, bottleneck: int, decoder: tuple[int, ...], h: int, w: int
) -> dict[str, dict[str, tuple[int, ...]]]:
    """The parameter shapes per collection of an architecture: ``model.init`` traced by ``eval_shape``."""
    import jax.numpy as jnp

    from ._model import DepthPriorNet

    model = DepthPriorNet(
        backbone=backbone, num_bins=num_bins, bottleneck_features=bottleneck, decoder_features=decoder
    )
    want = jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), jnp.zeros((1, h, w, 3))))
    return {coll: _shapes(dict(want.get(coll, {}))) for coll in ("params", "batch_stats")}


@functools.lru_cache(maxsize=16)
def _architecture_shapes(
    backbone: str, num_bins: int, bottleneck: int, decoder: tuple[int, ...], h: int, w: int
) -> dict[str, dict[str, tuple[int, ...]]]:
    """``traced_architecture_shapes``, read from the table where it holds the architecture. Cached: a
    process loads the same architecture again and again (each sequence of ``python -m eval``, tests)."""
    stored = _shapes_table().get(architecture_key(backbone, num_bins, bottleneck, decoder, h, w))
    if stored is not None:
        return stored
    return traced_architecture_shapes(backbone, num_bins, bottleneck, decoder, h, w)


def architecture_args(meta: dict) -> tuple:
    """(backbone, num_bins, bottleneck, decoder, h, w) of a checkpoint's metadata: what its parameter
    shapes depend on (``traced_architecture_shapes``, ``architecture_key``)."""
    return (
        meta["backbone"],
        int(meta["num_bins"]),
        int(meta["bottleneck_features"]),
        tuple(int(f) for f in meta["decoder_features"]),
        int(meta.get("height", 64)),
        int(meta.get("width", 64)),
    )


def _check_shapes(path: Path, meta: dict, variables: dict) -> None:
    try:
        want = _architecture_shapes(*architecture_args(meta))
    except ValueError as e:
        raise CheckpointError(f"{path}: {e}") from None
    for coll in ("params", "batch_stats"):
        ws, hs = want[coll], _shapes(variables[coll])
        for key in sorted(set(ws) | set(hs)):
            if key not in hs:
                raise CheckpointError(f"{path}: {coll} {key} missing from file")
            if key not in ws:
                raise CheckpointError(f"{path}: {coll} {key} in file is not in the {meta['backbone']} model")
            if ws[key] != hs[key]:
                raise CheckpointError(f"{path}: {coll} {key} has shape {hs[key]} in file, {ws[key]} expected")

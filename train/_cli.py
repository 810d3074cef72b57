"""``python -m train``: train the single-view prior network and export its single-file checkpoint.

Example (the shipped checkpoint):

    python -m train --data 7scenes:../shared/data/7scenes/redkitchen_even500:1.0 --data synthetic:16:0.5 \\
        --backbone efficientnet_lite0 --pretrained auto --steps 1200 --batch-size 4 \\
        --workdir runs/lite0 --export fusion_jax/assets/prior_efficientnet_lite0.msgpack

Misuse and unusable data exit 2 with one line. ``--resume`` continues from the latest orbax checkpoint in
``--workdir`` at the same step with the same batches (they depend only on --seed and the step).
TUM sequences are evaluation data and are refused.

Across processes and hosts (``jax.distributed``, train/_distributed.py): the same command on every
process, with ``--coordinator-address HOST:PORT --num-processes N --process-id I`` (or the variables
JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID); ``--batch-size`` is the global batch,
divisible by the number of devices of all processes together, and ``--workdir`` a folder every process
sees (orbax's checkpoints are written into it collectively).
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import time
from pathlib import Path

from fusion_jax import FusionConfig
from fusion_jax.data import DataError
from fusion_jax.network import BACKBONES, CheckpointError, PretrainedError, load_checkpoint

from . import _distributed
from ._data import DEFAULT_SYNTHETIC_DIR, SourceSpec, load_source, mean_bin_histogram, write_photos


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        sys.exit(2)


def _decoder(text: str) -> tuple[int, int, int]:
    try:
        v = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected three comma-separated ints, got {text!r}") from None
    if len(v) != 3 or min(v) < 1:
        raise argparse.ArgumentTypeError(f"expected three positive comma-separated ints, got {text!r}")
    return v


def _spec(text: str) -> SourceSpec:
    try:
        return SourceSpec.parse(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(
        prog="python -m train", description="Train the single-view depth/normal/boundary prior network."
    )
    ap.add_argument(
        "--data",
        type=_spec,
        action="append",
        required=True,
        help="KIND:ARG[:WEIGHT]: 7scenes:FOLDER, dvmvs:FOLDER (DeepVideoMVS layout, e.g. HoloLens), "
        "scannet:FOLDER, synthetic:NUM_SEQUENCES or realistic:NUM_SEQUENCES (synthetic rooms textured "
        "with every 10th real training frame of the run, with lights, camera noise and depth holes; "
        "repeatable)",
    )
    ap.add_argument(
        "--workdir", type=Path, default=Path("runs/prior"), help="orbax checkpoints + metrics.jsonl"
    )
    ap.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in --workdir")
    ap.add_argument(
        "--export", type=Path, default=None, help="write the single-file checkpoint here at the end"
    )
    ap.add_argument("--backbone", choices=BACKBONES, default="efficientnet_lite0")
    ap.add_argument(
        "--pretrained",
        default="auto",
        help="ImageNet encoder weights (.npz/.pth), 'none', or 'auto' (Lite0: the converted .npz if present)",
    )
    ap.add_argument(
        "--init-from",
        type=Path,
        default=None,
        help="start from this single-file checkpoint's weights (fine-tuning; same architecture)",
    )
    ap.add_argument("--num-bins", type=int, default=64)
    ap.add_argument("--min-depth", type=float, default=0.1)
    ap.add_argument("--max-depth", type=float, default=12.0)
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--height", type=int, default=192)
    ap.add_argument("--bottleneck-features", type=int, default=128)
    ap.add_argument("--decoder-features", type=_decoder, default=(64, 32, 16))
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--encoder-lr-scale", type=float, default=0.3)
    ap.add_argument("--warmup-steps", type=int, default=50)
    ap.add_argument("--weight-decay", type=float, default=1e-4)
    ap.add_argument("--normal-weight", type=float, default=5.0)
    ap.add_argument("--boundary-weight", type=float, default=2.0)
    ap.add_argument(
        "--canonical-focal",
        type=float,
        default=None,
        help="depth targets for a camera of this focal length in pixels at --width (default 0.9 x width; "
        "0 = metric depth as it is, the older networks' convention)",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ckpt-every", type=int, default=100)
    ap.add_argument("--val-every", type=int, default=0, help="steps between validations (0 = once per epoch)")
    ap.add_argument("--val-fraction", type=float, default=0.1, help="last fraction of each sequence held out")
    ap.add_argument("--log-every", type=int, default=10)
    ap.add_argument("--stop-at", type=int, default=None, help="stop after this step (as if interrupted)")
    ap.add_argument("--max-frames", type=int, default=None, help="at most this many frames per sequence")
    ap.add_argument("--synthetic-dir", type=Path, default=DEFAULT_SYNTHETIC_DIR)
    ap.add_argument("--synthetic-frames", type=int, default=30)
    ap.add_argument("--no-progress", action="store_true", help="plain JSON log lines instead of a tqdm bar")
    _distributed.add_arguments(ap)
    return ap


def _resolve_pretrained(args) -> tuple[str | None, str | None]:
    """(weights file or None, a note for the log or None). The note is printed only once the data has
    loaded, so that a run that fails on bad input prints its one error line and nothing else."""
    from .convert_efficientnet_lite0 import DEFAULT_NPZ

    if args.pretrained == "none":
        return None, None
    if args.pretrained == "auto":
        if args.backbone == "efficientnet_lite0" and DEFAULT_NPZ.is_file():
            return str(DEFAULT_NPZ), None
        return None, f"note: no ImageNet weights for {args.backbone} found; training from scratch"
    if not Path(args.pretrained).is_file():
        raise PretrainedError(f"pretrained weights not found: {args.pretrained}")
    return args.pretrained, None


GENERATED = ("synthetic", "realistic")  # source kinds whose ARG is a count of generated rooms, not a folder


def _lineage(meta: dict) -> dict:
    """What a fine-tuned network keeps of the checkpoint it started from: its training record, nested."""
    keys = ("command", "steps", "wall_time_s", "training_data", "train_config", "validation", "parent")
    return {k: meta[k] for k in keys if k in meta}


def main(argv: list[str] | None = None) -> int:
    from fusion_jax.data._xla_cache import enable_persistent_cache

    enable_persistent_cache()
    try:
        return _main(argv)
    except KeyboardInterrupt:  # before training started (reading data, compiling): nothing to save
        print("python -m train: error: interrupted before the first step; nothing saved", file=sys.stderr)
        return 130


def _main(argv: list[str] | None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    for name in ("steps", "batch_size", "ckpt_every", "log_every", "num_bins"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1")
    if not 0.0 <= args.val_fraction < 1.0:
        ap.error("--val-fraction must be in [0, 1)")
    if args.canonical_focal is None:
        args.canonical_focal = 0.9 * args.width
    if not (math.isfinite(args.canonical_focal) and args.canonical_focal >= 0):
        ap.error(f"--canonical-focal must be finite and >= 0, got {args.canonical_focal}")
    canonical_focal = args.canonical_focal or None
    try:
        config = FusionConfig(
            num_bins=args.num_bins,
            min_depth=args.min_depth,
            max_depth=args.max_depth,
            width=args.width,
            height=args.height,
        )
    except ValueError as e:
        ap.error(str(e))
    try:
        cluster = _distributed.resolve(args)
    except ValueError as e:
        ap.error(str(e))
    if cluster is not None:  # before anything touches a JAX device
        try:
            _distributed.initialize(cluster)
        except (RuntimeError, ValueError) as e:
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            ap.error(
                f"jax.distributed (process {cluster.process_id} of {cluster.num_processes}, coordinator "
                f"{cluster.coordinator_address}): {first}"
            )
    lead = cluster is None or cluster.process_id == 0

    # Heavy imports after argument checks so misuse fails fast.
    from ._loop import (
        TrainConfig,
        Trainer,
        TrainError,
        TrainInterrupted,
        constant_prior_l1_rel,
        init_variables,
        make_model,
        run,
    )

    parent = None
    try:
        if args.init_from is not None:  # fail fast, before reading data
            expected = {
                "backbone": args.backbone,
                "num_bins": config.num_bins,
                "bottleneck_features": args.bottleneck_features,
                "decoder_features": list(args.decoder_features),
            }
            parent = load_checkpoint(args.init_from, expected=expected)
            variables = parent.variables
        # Weights come from --init-from when given; otherwise ImageNet (or nothing) for the encoder.
        pretrained, note = (None, None) if args.init_from is not None else _resolve_pretrained(args)
        t = time.time()

        def load(spec, photos=None):
            return load_source(
                spec,
                config,
                val_fraction=args.val_fraction,
                synthetic_dir=args.synthetic_dir,
                synthetic_frames=args.synthetic_frames,
                max_frames=args.max_frames,
                photos=photos,
            )

        # Every process reads all sources (each then builds only its rows of each batch). Process 0 first:
        # it writes the synthetic scenes and photos that the others then find in place, not half-written.
        if not lead:
            _distributed.sync("python -m train: data written")
        # Real sources first: their training frames texture the realistic rooms.
        loaded = {i: load(s) for i, s in enumerate(args.data) if s.kind != "realistic"}
        if any(s.kind == "realistic" for s in args.data):
            photos = write_photos(list(loaded.values()), args.synthetic_dir / "photos")
            loaded |= {i: load(s, photos) for i, s in enumerate(args.data) if s.kind == "realistic"}
        sources = [loaded[i] for i in range(len(args.data))]
        if lead:
            _distributed.sync("python -m train: data written")
        print(
            "data: "
            + ", ".join(
                f"{s.spec.kind}:{s.spec.arg} {len(s.train)} train / {len(s.val)} val (weight {s.spec.weight})"
                for s in sources
            )
            + f" [{time.time() - t:.0f} s]"
            + (f" (process {cluster.process_id} of {cluster.num_processes})" if cluster else ""),
            file=sys.stderr,
        )
        if note and lead:
            print(note, file=sys.stderr)
        hist = mean_bin_histogram(sources, config)
        tc = TrainConfig(
            steps=args.steps,
            batch_size=args.batch_size,
            lr=args.lr,
            encoder_lr_scale=args.encoder_lr_scale,
            warmup_steps=args.warmup_steps,
            weight_decay=args.weight_decay,
            normal_weight=args.normal_weight,
            boundary_weight=args.boundary_weight,
            seed=args.seed,
            ckpt_every=args.ckpt_every,
            val_every=args.val_every,
            log_every=args.log_every,
            stop_at=args.stop_at,
            canonical_focal=canonical_focal,
        )
        model = make_model(args.backbone, config.num_bins, args.bottleneck_features, args.decoder_features)
        if args.init_from is None:
            variables = init_variables(model, config, args.seed, pretrained)
        trainer = Trainer(model, config, tc, variables)
        metadata = {
            "backbone": args.backbone,
            "num_bins": config.num_bins,
            "bottleneck_features": args.bottleneck_features,
            "decoder_features": list(args.decoder_features),
            "min_depth": config.min_depth,
            "max_depth": config.max_depth,
            "width": config.width,
            "height": config.height,
            "canonical_focal": canonical_focal,
            "pretrained": Path(pretrained).name if pretrained else None,
            "init_from": str(args.init_from) if args.init_from else None,
            "processes": 1 if cluster is None else cluster.num_processes,
            # The run's own record (the model card is generated from it, never edited by hand).
            "command": shlex.join(["python", "-m", "train", *(sys.argv[1:] if argv is None else argv)]),
            "parent": _lineage(parent.metadata) if parent is not None else None,
            "training_data": [
                {
                    "kind": s.spec.kind,
                    "source": s.spec.arg,
                    # Where it was, whatever the current folder (train.calibrate_fusion's held-out split).
                    **({} if s.spec.kind in GENERATED else {"path": str(Path(s.spec.arg).resolve())}),
                    "weight": s.spec.weight,
                    "train_frames": len(s.train),
                    "val_frames": len(s.val),
                }
                for s in sources
            ],
            "train_config": {k: v for k, v in vars(tc).items()},
            "mean_bin_histogram": [float(x) for x in hist],
            "constant_prior_val_l1_rel": constant_prior_l1_rel(sources, hist, config),
        }
        summary = run(
            trainer,
            sources,
            args.workdir,
            resume=args.resume,
            metadata=metadata,
            export_path=args.export,
            progress=not args.no_progress,
        )
    except TrainInterrupted as e:
        print(f"python -m train: {e}", file=sys.stderr)
        return 130
    except (DataError, PretrainedError, CheckpointError, TrainError) as e:
        print(
            f"python -m train: error: {str(e).splitlines()[0] if str(e) else type(e).__name__}",
            file=sys.stderr,
        )
        return 2
    print(json.dumps(summary))
    return 0

"""`python -m eval`: the paper's three ablation tables for a TUM sequence, or for the embedded default."""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import sys
from pathlib import Path

import fusion_jax as fj
from fusion_jax.data import (
    DEFAULT_EVAL_SEED,
    TUM_SEQUENCES,
    DataError,
    load_tum,
    resolve_tum_sequence,
    write_synthetic_sequence,
)

SYNTHETIC_DEFAULT = "synthetic"
SYNTHETIC_FRAMES = 40


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"FRAMES must be a positive integer, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"FRAMES must be a positive integer, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m eval",
        description="Run the mapper with ground-truth poses and print the paper's fusion, regularisation "
        "and warping tables. With no --seq: the embedded synthetic default scene.",
    )
    p.add_argument(
        "--seq", default=None, help=f"TUM sequence, e.g. fr1/xyz (known: {', '.join(TUM_SEQUENCES)})"
    )
    p.add_argument("--path", default=None, help="a sequence folder in TUM layout (instead of --seq)")
    p.add_argument(
        "--tum-root", default=os.environ.get("TUM_ROOT", "data/tum"), help="folder holding TUM sequences"
    )
    p.add_argument("--frames", type=positive_int, default=None, help="use only the first N frames")
    p.add_argument("--out", default="results", help="results folder (default: results)")
    p.add_argument("--prior", default="network", choices=("network", "uniform"), help="keyframe prior source")
    p.add_argument("--checkpoint", default=None, help="network checkpoint file (default: the shipped one)")
    p.add_argument(
        "--lambda-normal",
        type=float,
        default=None,
        help="normal-term weight (default: the network's calibrated value, else the paper's 1e7)",
    )
    p.add_argument(
        "--drop-unmatched",
        action="store_true",
        help="skip RGB frames with no depth frame within 0.02 s (default: an error naming the frame)",
    )
    p.add_argument("--no-download", action="store_true", help="never download a missing TUM sequence")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _parse(argv):
    parser = build_parser()

    def error(message):  # one line and exit code 2, not argparse's usage dump
        print(f"error: {message}", file=sys.stderr)
        raise SystemExit(2)

    parser.error = error
    return parser.parse_args(argv)


def load_sequence(args, config: fj.FusionConfig):
    """(display name, frames): a TUM sequence by name, or the synthetic default (written under data/)."""
    if args.path is not None:
        folder = Path(args.path)
        if not folder.is_dir():
            raise DataError(f"sequence folder {folder} does not exist")
        name = folder.name
    elif args.seq is None:
        folder = write_synthetic_sequence(
            Path("data") / f"synthetic_seed{DEFAULT_EVAL_SEED}",
            seed=DEFAULT_EVAL_SEED,
            num_frames=SYNTHETIC_FRAMES,
        )
        name = SYNTHETIC_DEFAULT
    else:
        folder = resolve_tum_sequence(args.seq, args.tum_root, download=not args.no_download)
        name = args.seq
    sequence = load_tum(folder, config=config, max_frames=args.frames, drop_unmatched=args.drop_unmatched)
    if len(sequence.frames) < 2:
        raise DataError(f"{folder}: need at least 2 usable frames, got {len(sequence.frames)}")
    return name, sequence


def main(argv=None) -> int:
    args = _parse(argv)
    if args.path is not None and args.seq is not None:
        print("error: give --seq or --path, not both", file=sys.stderr)
        return 2
    from .priors import make_prior_source
    from .report import markdown_tables, write_report
    from .run import evaluate_sequence

    config = fj.FusionConfig()
    try:
        name, sequence = load_sequence(args, config)
        prior_source = make_prior_source(args.prior, config, args.checkpoint)
        if args.lambda_normal is not None:
            config = dataclasses.replace(config, lambda_normal=args.lambda_normal)
        elif prior_source.lambda_normal is not None:
            config = dataclasses.replace(config, lambda_normal=prior_source.lambda_normal)
    except (DataError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    result = evaluate_sequence(sequence.frames, prior_source, config, progress=not args.no_progress)
    result.lambda_normal = config.lambda_normal
    out = write_report(result, name, config, Path(args.out) / re.sub(r"[^A-Za-z0-9_.-]", "_", name))
    print(markdown_tables(result, name))
    dropped = ", ".join(f"{k}: {v}" for k, v in sequence.dropped.items() if v) or "none"
    print(
        f"done: {len(result.keyframes)} keyframes from {result.frames} frames (dropped {dropped}) "
        f"in {result.wall_time_s:.1f} s; results in {out}/"
    )
    return 0

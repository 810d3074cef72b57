"""`python -m eval`: the paper's three ablation tables for a TUM sequence, or for the embedded default.

Several sequences (``--seq fr1/xyz,fr1/desk`` or ``--path A,B``): each evaluated as on its own, one after
another or as Ray tasks (``--ray``), then one combined table (eval/cluster.py)."""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import re
import shlex
import sys
from pathlib import Path

import fusion_jax as fj
from fusion_jax.data import (
    DEFAULT_EVAL_SEED,
    TUM_SEQUENCES,
    DataError,
    atomic_file,
    load_tum,
    resolve_tum_sequence,
    write_synthetic_sequence,
)

from .provenance import machine_record

SYNTHETIC_DEFAULT = "synthetic"
SYNTHETIC_FRAMES = 40


def _argument(parse, ok, message: str):
    """An argparse type: ``parse(text)``, refused with ``message`` (formatted with the text) unless ``ok``."""

    def convert(text: str):
        try:
            value = parse(text)
        except ValueError:
            value = None
        if value is None or not ok(value):
            raise argparse.ArgumentTypeError(message.format(repr(text)))
        return value

    return convert


positive_int = _argument(int, lambda v: v > 0, "FRAMES must be a positive integer, got {}")
weight = _argument(float, lambda v: math.isfinite(v) and v >= 0, "a weight must be finite and >= 0, got {}")
seconds = _argument(float, math.isfinite, "--time-offset must be a finite number of seconds, got {}")
resolution = _argument(
    lambda t: tuple(int(x) for x in t.split("x")),
    lambda wh: len(wh) == 2 and min(wh) >= 8,
    "--resolution must be WIDTHxHEIGHT (at least 8x8), got {}",
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m eval",
        description="Run the mapper with ground-truth poses and print the paper's fusion, regularisation "
        "and warping tables. With no --seq: the embedded synthetic default scene.",
    )
    p.add_argument(
        "--seq",
        default=None,
        help=f"TUM sequence, e.g. fr1/xyz, or several, comma-separated (known: {', '.join(TUM_SEQUENCES)})",
    )
    p.add_argument(
        "--path", default=None, help="a sequence folder in TUM layout, or several, comma-separated"
    )
    p.add_argument(
        "--tum-root", default=os.environ.get("TUM_ROOT", "data/tum"), help="folder holding TUM sequences"
    )
    p.add_argument("--frames", type=positive_int, default=None, help="use only the first N frames")
    p.add_argument(
        "--resolution",
        type=resolution,
        default=None,
        metavar="WIDTHxHEIGHT",
        help="keyframe resolution (default: the paper's 256x192, what the committed results use)",
    )
    p.add_argument("--out", default="results", help="results folder (default: results)")
    p.add_argument("--prior", default="network", choices=("network", "uniform"), help="keyframe prior source")
    p.add_argument("--checkpoint", default=None, help="network checkpoint file (default: the shipped one)")
    p.add_argument(
        "--lambda-normal",
        type=weight,
        default=None,
        help="normal-term weight (default: the network's calibrated value, else the paper's 1e7)",
    )
    p.add_argument(
        "--calibration",
        default="fitted",
        choices=("fitted", "paper"),
        help="likelihood calibration: the checkpoint's fitted one (default; the paper's model when it has "
        "none) or the paper's (raw network prior, softmax(-SSD / 2) per frame, independent frames)",
    )
    p.add_argument(
        "--no-scale-adapt",
        action="store_true",
        help="keep the network's metric scale (the paper's prior); default: the checkpoint's fitted "
        "scale-adaptive prior, whose scale each keyframe estimates from its frames",
    )
    p.add_argument(
        "--no-pose-refinement",
        action="store_true",
        help="fuse every frame at its given pose (the paper's model); default with the network prior: "
        "where the camera barely translates, its rotation relative to the keyframe is refined "
        "photometrically first (fusion_jax.refine_pose)",
    )
    p.add_argument(
        "--strict",
        action="store_true",
        help="an RGB frame that gets no depth frame in the association is an error (default: skipped "
        "and counted, as TUM's associate.py does)",
    )
    p.add_argument(
        "--time-offset",
        type=seconds,
        default=0.0,
        metavar="SECONDS",
        help="added to the ground-truth timestamps before the poses are read (associate.py's --offset); "
        "default 0",
    )
    p.add_argument("--no-download", action="store_true", help="never download a missing TUM sequence")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--no-figures",
        action="store_true",
        help="write tables.md and metrics.json only, no PNG figures (matplotlib takes seconds per "
        "sequence: for batches of sequences)",
    )
    p.add_argument(
        "--record",
        action="store_true",
        help="also write the summary OUT/<sequence>.json that `make readme` renders (the committed results)",
    )
    p.add_argument(
        "--ray",
        default=None,
        metavar="auto|ADDRESS",
        help="each sequence a Ray task: 'auto' (this machine's cluster, else a new local one) or a cluster "
        "address (HOST:6379, ray://HOST:10001); default: one after another in this process",
    )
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
    sequence = load_tum(
        folder, config=config, max_frames=args.frames, strict=args.strict, time_offset=args.time_offset
    )
    if len(sequence.frames) < 2:
        d = sequence.dropped
        raise DataError(
            f"{folder}: need at least 2 usable frames, got {len(sequence.frames)} "
            f"({d.get('no_pose', 0)} RGB frames dropped for lying outside the ground-truth time span, "
            f"{d.get('no_depth', 0)} for having no depth frame)"
        )
    return name, sequence


def _dropped_text(dropped: dict[str, int]) -> str:
    what = {"no_depth": "no depth frame", "no_pose": "no ground-truth pose"}
    return ", ".join(f"{v} with {what.get(k, k)}" for k, v in dropped.items() if v) or "none"


def main(argv=None) -> int:
    args = _parse(argv)
    from fusion_jax.data._xla_cache import enable_persistent_cache

    enable_persistent_cache()
    if args.path is not None and args.seq is not None:
        print("error: give --seq or --path, not both", file=sys.stderr)
        return 2
    if "," in (args.seq or args.path or "") or args.ray is not None:
        from .cluster import evaluate_many

        return evaluate_many(args, argv)
    return run_one(args, argv)


def run_one(args, argv=None) -> int:
    """One sequence (``args.seq`` or ``args.path``, or the default): the exit code, errors on stderr."""
    out = Path(args.out)
    try:
        return _run(args, out, argv)
    except KeyboardInterrupt:
        # Results are written into a temporary folder and renamed into place: nothing half-written.
        print(f"error: interrupted; {out}/{_safe_name(args)} unchanged", file=sys.stderr)
        return 130


def _safe_name(args) -> str:
    """The results folder's name: the sequence's (as ``load_sequence`` names it), filesystem-safe."""
    if args.path is not None:
        name = Path(args.path).name
    else:
        name = args.seq or SYNTHETIC_DEFAULT
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name)


def _run(args, out_root: Path, argv=None) -> int:
    from .priors import make_prior_source
    from .report import markdown_tables, write_report
    from .run import evaluate_sequence

    config = fj.FusionConfig()
    if args.resolution is not None:
        config = dataclasses.replace(config, width=args.resolution[0], height=args.resolution[1])
    try:
        name, sequence = load_sequence(args, config)
        prior_source = make_prior_source(args.prior, config, args.checkpoint)
        if args.calibration == "paper":
            prior_source.calibration, prior_source.calibration_name = fj.PaperLikelihood(), "paper"
        if args.no_scale_adapt:
            prior_source.scale_model, prior_source.scale_name = fj.FixedScale(), "fixed"
    except (DataError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    # Off with the uniform prior: the alignment weighs depths by the network's distribution (fj.refine_pose).
    off = args.no_pose_refinement or args.prior != "network"
    refinement = fj.NoPoseRefinement() if off else fj.RotationRefinement()
    result = evaluate_sequence(
        sequence.frames,
        prior_source,
        config,
        lambda_normal=args.lambda_normal,  # None: the source's fitted lambda (evaluate_sequence)
        pose_refinement=refinement,
        progress=not args.no_progress,
    )
    result.dropped = dict(sequence.dropped)
    result.command = shlex.join(["python", "-m", "eval", *(sys.argv[1:] if argv is None else argv)])
    result.machine = machine_record()
    out = write_report(result, name, config, out_root / _safe_name(args), figures=not args.no_figures)
    if args.record:  # the summary the README's results are made from (results/<name>.json, committed)
        with atomic_file(out_root / f"{_safe_name(args)}.json") as tmp:
            tmp.write_text((out / "metrics.json").read_text())
    print(markdown_tables(result, name))
    print(
        f"done: {len(result.keyframes)} keyframes from {result.frames} frames "
        f"(RGB frames dropped: {_dropped_text(sequence.dropped)}) "
        f"in {result.wall_time_s:.1f} s; results in {out}/"
    )
    return 0

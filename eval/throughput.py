"""`python -m eval.throughput`: the times users feel, end to end, each command a fresh process as they run it.

1. ``fusion-jax reconstruct`` on a real TUM sequence given as a user has it: the ``rgb/`` image folder,
   its ``groundtruth.txt`` as TUM poses and the camera's published intrinsics and distortion (no depth is
   read). Frames per second of the whole command (start, loading, network, mapping, extraction, cloud,
   mesh and viewer included), with a cold compilation cache and again warm; the cloud must not be empty.
2. ``python -m eval --seq SEQ`` (``make eval``) with a cold compilation cache and again warm: wall times,
   the warm run's saving, and whether the paper's rows are unchanged between the two.

Each run gets its own fresh cache folder (``FUSION_JAX_CACHE_DIR``): "cold" is that folder empty (every
program compiled), "warm" the same folder after the cold run. Writes results/throughput.json with its
provenance; the README's section is generated from it (``python -m eval.readme``). Wall times depend on
the machine and its load: the record keeps the CPU model and the load average before each run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from .provenance import command_line, provenance

# TUM RGB-D's Freiburg 1 camera (the dataset's published calibration of the colour camera).
TUM_FR1 = {
    "fx": 517.3,
    "fy": 516.5,
    "cx": 318.6,
    "cy": 255.3,
    "distortion": [0.2624, -0.9531, -0.0054, 0.0026, 1.1633],
}
# The rows of `make eval` whose metrics must be the same, cold or warm (the paper's and ours).
ROWS = ("network", "photometric", "fused")
# The thresholds issue 23 set for this machine class (2 cores): frames/s of reconstruct, warm eval seconds,
# and the warm eval's saving over the cold one.
TARGETS = {"reconstruct_fps": 6.0, "eval_warm_s": 90.0, "eval_warm_saving": 0.25}


def _load() -> float:
    return round(os.getloadavg()[0], 2)


def _timed(argv: list[str], env: dict) -> tuple[float, subprocess.CompletedProcess]:
    start = time.perf_counter()
    proc = subprocess.run(argv, env=env, capture_output=True, text=True)
    return time.perf_counter() - start, proc


def _fail(what: str, proc: subprocess.CompletedProcess) -> None:
    tail = (proc.stderr or proc.stdout).strip().splitlines()[-5:]
    raise SystemExit(
        f"python -m eval.throughput: error: {what} exited {proc.returncode}: " + " | ".join(tail)
    )


def reconstruct_runs(sequence: Path, work: Path, env: dict) -> dict:
    """Cold and warm ``fusion-jax reconstruct`` of ``sequence``/rgb with its TUM poses."""
    images = sorted((sequence / "rgb").glob("*.png"))
    if not images or not (sequence / "groundtruth.txt").is_file():
        raise SystemExit(f"python -m eval.throughput: error: {sequence}: need rgb/*.png and groundtruth.txt")
    k = TUM_FR1
    exe = str(Path(sys.executable).with_name("fusion-jax"))
    runs = {}
    for run in ("cold", "warm"):
        out = work / f"reconstruct_{run}"
        argv = [
            exe, "reconstruct", str(sequence / "rgb"), "--poses", str(sequence / "groundtruth.txt"),
            "--format", "tum", "--skip-unposed", "--fx", str(k["fx"]), "--fy", str(k["fy"]),
            "--cx", str(k["cx"]), "--cy", str(k["cy"]), "--distortion", *map(str, k["distortion"]),
            "--out", str(out), "--no-progress",
        ]  # fmt: skip
        load = _load()
        wall, proc = _timed(argv, env)
        if proc.returncode != 0:
            _fail(f"fusion-jax reconstruct ({run})", proc)
        summary = json.loads((out / "summary.json").read_text())
        frames = int(summary["frames"])
        runs[run] = {
            "wall_time_s": round(wall, 2),
            "frames": frames,
            "fps": round(frames / wall, 3),
            "keyframes": len(summary["keyframes"]),
            "points": int(summary["points"]),
            "timings_s": summary.get("timings_s"),
            "stderr": proc.stderr.strip()[-2000:],
            "load_average_1min": load,
        }
    runs["command"] = " ".join(["fusion-jax", *argv[1:]]).replace(str(work), "<tmp>")
    return runs


def _rows(metrics: dict) -> dict:
    return {row: metrics["fusion"][row] for row in ROWS}


def eval_runs(seq: str, tum_root: str, work: Path, env: dict, frames: int | None) -> dict:
    """Cold and warm ``python -m eval --seq seq``: wall times and the paper's rows of each."""
    runs = {}
    for run in ("cold", "warm"):
        out = work / f"eval_{run}"
        argv = [sys.executable, "-m", "eval", "--seq", seq, "--tum-root", tum_root, "--no-progress"]
        argv += ["--out", str(out)] + (["--frames", str(frames)] if frames else [])
        load = _load()
        wall, proc = _timed(argv, env)
        if proc.returncode != 0:
            _fail(f"python -m eval ({run})", proc)
        (metrics_path,) = out.rglob("metrics.json")
        metrics = json.loads(metrics_path.read_text())
        runs[run] = {"wall_time_s": round(wall, 2), "rows": _rows(metrics), "load_average_1min": load}
    cold, warm = runs["cold"], runs["warm"]
    runs["warm_saving"] = round(1.0 - warm["wall_time_s"] / cold["wall_time_s"], 4)
    runs["rows_unchanged"] = all(
        abs(cold["rows"][r]["l1_rel"] - warm["rows"][r]["l1_rel"]) <= 1e-3 for r in ROWS
    )
    runs["command"] = f"python -m eval --seq {seq} --tum-root {tum_root} --no-progress"
    return runs


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m eval.throughput", description=__doc__.splitlines()[0])
    p.add_argument("--tum-root", default="../shared/data/tum", help="folder holding the TUM sequences")
    p.add_argument("--seq", default="fr1/rpy", help="the TUM sequence of both measurements")
    p.add_argument("--frames", type=int, default=None, help="eval: only the first N frames")
    p.add_argument("--skip-eval", action="store_true", help="only the reconstruct runs")
    p.add_argument("--out", default="results/throughput.json")
    args = p.parse_args(argv)
    from fusion_jax.data import TUM_SEQUENCES  # the names `make eval` takes (fr1/rpy -> its folder)

    if args.seq not in TUM_SEQUENCES:
        known = ", ".join(TUM_SEQUENCES)
        print(f"python -m eval.throughput: error: --seq {args.seq}: not one of {known}", file=sys.stderr)
        return 2
    sequence = Path(args.tum_root) / TUM_SEQUENCES[args.seq].folder
    if not sequence.is_dir():
        print(f"python -m eval.throughput: error: {sequence}: no such folder (--tum-root)", file=sys.stderr)
        return 2
    record = {**provenance(command_line("eval.throughput", argv)), "sequence": str(sequence)}
    with tempfile.TemporaryDirectory(prefix="fusion_jax_throughput_") as tmp:
        work = Path(tmp)

        def fresh_env(name: str) -> dict:
            """The environment with a cache folder of its own, not yet created (cold), in ``work``."""
            env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
            return dict(env, FUSION_JAX_CACHE_DIR=str(work / f"cache_{name}"), FUSION_JAX_CACHE="1")

        record["reconstruct"] = reconstruct_runs(sequence, work, fresh_env("reconstruct"))
        if not args.skip_eval:
            record["eval"] = eval_runs(args.seq, args.tum_root, work, fresh_env("eval"), args.frames)
    rec = record["reconstruct"]["warm"]
    verdicts = {"reconstruct_fps": (rec["fps"], rec["fps"] >= TARGETS["reconstruct_fps"])}
    if "eval" in record:
        ev = record["eval"]
        verdicts["eval_warm_s"] = (
            ev["warm"]["wall_time_s"],
            ev["warm"]["wall_time_s"] <= TARGETS["eval_warm_s"],
        )
        verdicts["eval_warm_saving"] = (ev["warm_saving"], ev["warm_saving"] >= TARGETS["eval_warm_saving"])
    record["targets"] = {
        k: {"target": TARGETS[k], "value": v, "met": bool(ok)} for k, (v, ok) in verdicts.items()
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=1) + "\n")
    for k, t in record["targets"].items():
        print(f"{k}: {t['value']} (target {'>=' if k != 'eval_warm_s' else '<='} {t['target']}: "
              f"{'met' if t['met'] else 'MISSED'})")  # fmt: skip
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

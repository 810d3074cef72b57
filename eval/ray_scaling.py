"""`python -m eval.ray_scaling`: wall time of one multi-sequence `python -m eval` run one after another
against the same run as tasks on a local Ray cluster of ``--workers`` CPUs, on this machine.

The sequences are synthetic scenes of different seeds (written under data/, as the default scene is).
Each run is a fresh process with an empty compilation cache of its own, its start, imports and
compilations included (every Ray worker compiles its own programs; the sequential run compiles once).
``--repeats`` pairs, the order alternating (the machine may be shared: a busy spell slows whichever run
it falls on), each run's 1-minute load average recorded before it. Both runs' metrics are checked to be
equal. Writes ``--out`` (results/ray_scaling.json) with its provenance (``eval.provenance``).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from fusion_jax.data import atomic_file, write_synthetic_sequence

from .provenance import command_line, provenance

ROOT = Path(__file__).resolve().parents[1]
RUN_RECORD = ("wall_time_s", "stage_times_s", "command", "machine")
RAY_DRIVER = (
    "import sys, ray; ray.init(num_cpus=int(sys.argv[1]), include_dashboard=False); "
    "from eval.cli import main; sys.exit(main(sys.argv[2:]))"
)


def _timed(cmd: list[str], cache: str) -> float:
    # An empty persistent compilation cache of its own: each run compiles from scratch, whichever ran first.
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env["FUSION_JAX_CACHE_DIR"] = cache
    start = time.perf_counter()
    r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    took = time.perf_counter() - start
    if r.returncode != 0:
        raise SystemExit(f"error: {shlex.join(cmd)} exited {r.returncode}: {r.stderr.strip()[-2000:]}")
    return took


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m eval.ray_scaling", description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="21,22,23", help="synthetic scene seeds, one sequence each")
    p.add_argument("--frames", type=int, default=24, help="frames per sequence")
    p.add_argument("--workers", type=int, default=2, help="CPUs of the local Ray cluster")
    p.add_argument("--prior", default="network", choices=("network", "uniform"))
    p.add_argument("--repeats", type=int, default=2, help="pairs of runs, the order alternating")
    p.add_argument("--out", type=Path, default=ROOT / "results" / "ray_scaling.json")
    args = p.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    data = ROOT / "data"
    folders = [
        write_synthetic_sequence(data / f"synthetic_seed{s}_{args.frames}", seed=s, num_frames=args.frames)
        for s in seeds
    ]
    common = ["--path", ",".join(map(str, folders)), "--prior", args.prior, "--no-progress"]
    pairs, equal = [], True
    for repeat in range(args.repeats):
        with tempfile.TemporaryDirectory(prefix="ray_scaling_") as tmp:
            commands = {
                "sequential": [sys.executable, "-m", "eval", *common, "--out", f"{tmp}/sequential"],
                "ray": [
                    sys.executable, "-c", RAY_DRIVER, str(args.workers), *common, "--out", f"{tmp}/ray",
                    "--ray", "auto",
                ],
            }  # fmt: skip
            pair: dict = {"load_average_1min": {}, "wall_time_s": {}}
            for kind in sorted(commands, reverse=repeat % 2 == 1):
                pair["load_average_1min"][kind] = round(os.getloadavg()[0], 2)
                pair["wall_time_s"][kind] = round(_timed(commands[kind], f"{tmp}/xla_{kind}"), 1)
            per_sequence = pair["per_sequence_wall_time_s"] = {}
            for f in folders:
                runs = {k: json.loads((Path(tmp, k, f.name, "metrics.json")).read_text()) for k in commands}
                scores = [{k: v for k, v in m.items() if k not in RUN_RECORD} for m in runs.values()]
                equal &= scores[0] == scores[1]
                per_sequence[f.name] = {k: round(m["wall_time_s"], 1) for k, m in runs.items()}
            pair["speedup"] = round(pair["wall_time_s"]["sequential"] / pair["wall_time_s"]["ray"], 3)
            pairs.append(pair)
    best = {k: min(p["wall_time_s"][k] for p in pairs) for k in ("sequential", "ray")}
    paths = ",".join(str(f.relative_to(ROOT)) for f in folders)
    record = {
        **provenance(command_line("eval.ray_scaling", argv)),
        "sequences": [f.name for f in folders],
        "frames": args.frames,
        "prior": args.prior,
        "ray_workers": args.workers,
        "runs": {
            "sequential": shlex.join(["python", "-m", "eval", "--path", paths, *common[2:], "--out", "TMP"]),
            "ray": f"the same with --ray auto, in a process that first ran ray.init(num_cpus={args.workers})",
        },
        "pairs": pairs,
        # The least-disturbed run of each kind (a shared machine only ever slows a run down).
        "best_wall_time_s": best,
        "speedup_of_best": round(best["sequential"] / best["ray"], 3),
        "metrics_equal": equal,
    }
    with atomic_file(args.out) as tmp_file:
        tmp_file.write_text(json.dumps(record, indent=1) + "\n")
    print(json.dumps(record, indent=1))
    return 0 if equal else 1


if __name__ == "__main__":
    sys.exit(main())

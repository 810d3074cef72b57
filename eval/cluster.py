"""`python -m eval` over several sequences: ``--seq fr1/xyz,fr1/desk`` or ``--path A,B,C``.

Each sequence is evaluated exactly as ``python -m eval --seq fr1/xyz`` would (its own OUT/<name>/ folder,
written atomically; ``--record``: its OUT/<name>.json), one after another in this process or, with
``--ray auto|ADDRESS``, one Ray task each (``fusion_jax.cluster.run_tasks``). A sequence that fails is
reported by name and the others' results stay. Then OUT/combined.md: one row per sequence that
succeeded (``eval.report.combined_table``, from the metrics.json each task wrote and returned), and the
failed ones by name.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from fusion_jax.cluster import ClusterError, Task, echo, exit_code, report_failures, run_tasks
from fusion_jax.data import atomic_file

COMBINED = "combined.md"


def split_sequences(args: argparse.Namespace) -> list[argparse.Namespace]:
    """One copy of ``args`` per comma-separated ``--seq`` / ``--path`` entry (ValueError for an empty one)."""
    key = "seq" if args.seq is not None else "path" if args.path is not None else None
    if key is None:  # the embedded synthetic default
        return [args]
    text = getattr(args, key)
    items = [x.strip() for x in text.split(",")]
    if not all(items):
        raise ValueError(f"--{key} {text!r}: an empty entry between commas")
    return [argparse.Namespace(**{**vars(args), key: x}) for x in items]


def _evaluate_task(namespace: dict, argv: list[str] | None) -> tuple[int, dict | None]:
    """One sequence, as ``python -m eval`` alone runs it; its metrics.json comes back as the value (so the
    driver has it even where it cannot read the worker's OUT)."""
    from fusion_jax.data._xla_cache import enable_persistent_cache

    from .cli import _safe_name, run_one

    enable_persistent_cache()  # in a Ray worker as in the command (where this repeats its own call)
    args = argparse.Namespace(**namespace)
    code = run_one(args, argv)
    if code != 0:
        return code, None
    return code, json.loads((Path(args.out) / _safe_name(args) / "metrics.json").read_text())


def evaluate_many(args: argparse.Namespace, argv: list[str] | None) -> int:
    from .cli import _safe_name
    from .report import combined_table

    start = time.perf_counter()
    try:
        runs = split_sequences(args)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    names = [_safe_name(a) for a in runs]
    clash = sorted({n for n in names if names.count(n) > 1})
    if clash:
        same = ", ".join(clash)
        print(f"error: sequences of the same name ({same}) would share OUT/<name>", file=sys.stderr)
        return 2
    argv = sys.argv[1:] if argv is None else list(argv)
    tasks = []
    for a in runs:
        one = dict(vars(a))
        if args.ray is not None:
            one["no_progress"] = True  # a bar in a captured stream is noise
        tasks.append(Task(a.seq or a.path or "synthetic", _evaluate_task, (one, argv)))
    try:
        outcomes = run_tasks(tasks, args.ray, on_done=echo if args.ray is not None else None)
    except ClusterError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    metrics = [o.value for o in outcomes if o.ok]
    failed = [o for o in outcomes if not o.ok]
    where = f"as Ray tasks ({args.ray})" if args.ray is not None else "one after another"
    text = [
        f"# {len(metrics)} of {len(outcomes)} sequences, {where}, in {time.perf_counter() - start:.1f} s",
        "",
        "Averaged over keyframes; each sequence's own tables are in its folder beside this file.",
        "",
        combined_table(metrics),
    ]
    if failed:
        text += ["", "Failed: " + "; ".join(f"{o.name} ({o.error})" for o in failed)]
    out = Path(args.out) / COMBINED
    with atomic_file(out) as tmp:
        tmp.write_text("\n".join(text) + "\n")
    print("\n".join(text))
    report_failures(outcomes, "sequences")
    print(f"combined table: {out}")
    return exit_code(outcomes)

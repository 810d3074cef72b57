"""`python -m train.calibrate_extraction CKPT`: fit the extraction's stopping rule together with lambda.

At the calibrated lambda a lower extraction cost has given a worse depth map (on the bench keyframe,
L1-rel: argmax 0.123, the paper's GD100 0.121, StencilNewton to 100 steps 0.165, converged 0.202): the
solver's step cap acted as an early stop, and lambda (``train.calibrate``) was tuned with it. This
fits the pair explicitly: a grid of lambda (``LAMBDA_GRID`` of ``train.calibrate`` and values near
its choice) x step budget of ``StencilNewton`` (``max_steps``; ``CONVERGED_STEPS`` stands for the
solve to convergence), each scored by the mean L1-rel of the extracted depth against the ground truth on
real held-out volumes, never TUM:

- the sources of ``train.calibrate_fusion`` (``load_inputs``: the HoloLens and 7-Scenes frames the
  network did not train on, ``held_out_frames``);
- a keyframe every ``--every`` frames fused with its ``--following`` frames as the mapper fuses it
  (``calibrate_fusion.fused_keyframe``: the network's likelihood calibration and scale model, the
  sequence's scale belief handed from keyframe to keyframe), extracted from its argmax.

Each (lambda, keyframe) is one solve (``StencilNewton.iterates``: the iterate at every budget of one
loop). The score averages each source's keyframe mean (each source once, as ``train.calibrate_fusion``
does). A rule is eligible when its cost is below that of the paper's GD100 at the same lambda on every
volume (it must out-minimise the reference it replaces); of the eligible, the lowest score wins, and a
rule within ``--tie`` of it that takes fewer steps wins over it. The tail that ``train.calibrate_fusion``
held out of its fit (``--holdout``) is scored on its own as well. In the same process the chosen rule,
GD100 and the converged solve are timed on each volume.

``--cg-steps`` sets the conjugate-gradient steps of each Newton system (``StencilNewton.cg_steps``) for
every solve of the fit, the rule and the converged reference alike: fewer make each step cheaper and
each Newton direction rougher, which the fit then scores like any other setting.

The rule goes into the checkpoint's metadata (atomically) as ``extraction`` (``lambda_normal``,
``max_steps``, ``cg_steps``, ``rtol``, ``atol``, ``early_stop`` and the fit's records), ``lambda_normal``
is set to its lambda (``PriorNetwork.extraction_solver`` reads both), and the report into ``--report``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import fusion_jax as fj
from eval.bench import median_ms
from eval.metrics import depth_metrics
from eval.provenance import command_line, provenance
from fusion_jax.data import DataError, atomic_file
from fusion_jax.network import CheckpointError, save_checkpoint

from .calibrate import LAMBDA_GRID
from .calibrate_fusion import current_metadata, fused_keyframe, keyframe_starts, load_inputs

LAMBDAS = tuple(sorted({lam for lam in LAMBDA_GRID if lam > 0} | {3.0, 30.0}))
BUDGETS = (2, 3, 4, 6, 8, 12, 16, 25, 50, 100)
CONVERGED_STEPS = 1000  # "converged": StencilNewton's tolerance, with a budget it does not reach
TIE = 0.002


@dataclasses.dataclass
class Volume:
    """One keyframe's fused volume, what its normal term reads, its camera and its ground truth."""

    source: str
    name: str
    probabilities: np.ndarray  # (H, W, K)
    prior: fj.Prior
    intrinsics: fj.Intrinsics
    gt: np.ndarray
    tail: bool  # in the tail train.calibrate_fusion held out of its fit


def fused_volumes(sources, config, network, every, following, holdout, log) -> list[Volume]:
    """Every keyframe of every source, fused as the mapper fuses it (``fused_keyframe``)."""
    out = []
    for name, frames, source_network in sources:
        starts, n_held = keyframe_starts(frames, every, following, holdout)
        sequence = None
        for j, start in enumerate(starts):
            kf = frames[start]
            prior = source_network.predict(kf.image, kf.intrinsics)
            state = fused_keyframe(
                frames, start, following, prior, config, network.likelihood, network.scale_model, sequence
            )
            sequence = fj.sequence_scale(state)
            tail = j >= len(starts) - n_held
            out.append(
                Volume(
                    name, kf.name, np.asarray(state.probabilities), state.prior, kf.intrinsics, kf.depth, tail
                )
            )
        log(f"{name}: {len(starts)} keyframes fused")
    return out


@eqx.filter_jit
def _trace(probabilities, intrinsics, config, regulariser, budgets, cg_steps):
    """(depths, costs, steps, converged) of StencilNewton from the argmax at each budget (one loop)."""
    cost = fj.extraction_cost(probabilities, intrinsics, config, regulariser)
    depth0 = fj.argmax_depth(probabilities, config)
    depths, steps, converged = fj.StencilNewton(cg_steps=cg_steps).iterates(cost, depth0, budgets)
    return depths, jax.lax.map(cost, depths), steps, converged


def _l1(depth, gt) -> float:
    return depth_metrics(np.asarray(depth), gt)["l1_rel"]


def score_grid(
    volumes: list[Volume], config, lambdas, budgets, log=None, cg_steps: int = fj.StencilNewton.cg_steps
) -> dict:
    """Per lambda: GD100's, the argmax's and each budget's per-volume L1-rel, cost and steps (each Newton
    system solved with ``cg_steps`` CG steps)."""
    budgets = tuple(sorted(set(budgets)))
    grid = {}
    argmax = [_l1(fj.argmax_depth(v.probabilities, config), v.gt) for v in volumes]
    for lam in lambdas:
        rows = {b: {"l1_rel": [], "cost": [], "steps": [], "converged": []} for b in budgets}
        gd = {"l1_rel": [], "cost": []}
        t0 = time.perf_counter()
        for v in volumes:
            reg = fj.NormalRegulariser.from_prior(v.prior, weight=lam)
            depths, costs, steps, converged = _trace(
                jnp.asarray(v.probabilities), v.intrinsics, config, reg, budgets, cg_steps
            )
            for i, b in enumerate(budgets):
                rows[b]["l1_rel"].append(_l1(depths[i], v.gt))
                rows[b]["cost"].append(float(costs[i]))
                rows[b]["steps"].append(int(steps[i]))
                rows[b]["converged"].append(bool(converged[i]))
            e = fj.extract_depth(v.probabilities, v.intrinsics, config, regulariser=reg, solver=fj.PaperGD())
            gd["l1_rel"].append(_l1(e.depth, v.gt))
            gd["cost"].append(float(e.cost))
        grid[lam] = {"budgets": rows, "gd100": gd}
        if log:
            best = min(budgets, key=lambda b: float(np.mean(rows[b]["l1_rel"])))
            log(
                f"lambda {lam:g}: best budget {best} L1-rel {np.mean(rows[best]['l1_rel']):.4f}, "
                f"GD100 {np.mean(gd['l1_rel']):.4f} ({time.perf_counter() - t0:.0f} s)"
            )
    return {"argmax": argmax, "lambdas": grid}


def source_mean(values, volumes: list[Volume], keep=None) -> float:
    """The mean of each source's mean over its volumes (each source once), of those ``keep`` selects."""
    keep = keep or (lambda v: True)
    per = {}
    for x, v in zip(values, volumes, strict=True):
        if keep(v):
            per.setdefault(v.source, []).append(x)
    return float(np.mean([np.mean(xs) for xs in per.values()])) if per else float("nan")


def candidates(grid: dict, volumes: list[Volume]) -> list[dict]:
    """One record per (lambda, budget): its scores (all volumes, and the fusion fit's held-out tail),
    mean steps, its cost against GD100's, and whether it is eligible (below GD100's cost everywhere)."""
    out = []
    for lam, g in grid["lambdas"].items():
        gd_cost = np.asarray(g["gd100"]["cost"])
        for b, r in g["budgets"].items():
            cost = np.asarray(r["cost"])
            out.append(
                {
                    "lambda_normal": float(lam),
                    "max_steps": int(b),
                    "l1_rel": source_mean(r["l1_rel"], volumes),
                    "l1_rel_tail": source_mean(r["l1_rel"], volumes, lambda v: v.tail),
                    "l1_rel_keyframe_mean": float(np.mean(r["l1_rel"])),
                    "mean_steps": float(np.mean(r["steps"])),
                    "all_converged": bool(all(r["converged"])),
                    "cost_minus_gd100_rel": float(np.mean((cost - gd_cost) / np.abs(gd_cost))),
                    "below_gd100": bool(np.all(cost < gd_cost)),
                }
            )
    return out


def select(rows: list[dict], tie: float = TIE) -> dict:
    """The eligible row (``below_gd100``) with the lowest ``l1_rel``; of those within ``tie`` of it, the
    one with the fewest ``mean_steps`` (then the lower score). ValueError when none is eligible."""
    eligible = [r for r in rows if r["below_gd100"]]
    if not eligible:
        raise ValueError("no (lambda, budget) reaches a lower cost than GD100 on every volume")
    best = min(r["l1_rel"] for r in eligible)
    near = [r for r in eligible if r["l1_rel"] <= best + tie]
    return min(near, key=lambda r: (r["mean_steps"], r["l1_rel"]))


def rule_solver(
    row: dict, converged_steps: int = CONVERGED_STEPS, cg_steps: int = fj.StencilNewton.cg_steps
) -> fj.StencilNewton:
    """The solver of a chosen row: its budget as a fitted early stop, or the solve to convergence."""
    if row["max_steps"] >= converged_steps:
        return fj.StencilNewton(max_steps=row["max_steps"], cg_steps=cg_steps)
    return fj.StencilNewton(max_steps=row["max_steps"], cg_steps=cg_steps, early_stop=True)


def timings(volumes: list[Volume], config, lam: float, solvers: dict, repeats: int) -> dict:
    """Per solver: the sum over volumes of each extraction's median time (ms, ``eval.bench.median_ms``),
    measured here, one after the other on each volume."""
    total = {k: 0.0 for k in solvers}

    def extraction(v, reg, solver):
        return lambda: fj.extract_depth(v.probabilities, v.intrinsics, config, regulariser=reg, solver=solver)

    for v in volumes:
        reg = fj.NormalRegulariser.from_prior(v.prior, weight=lam)
        for k, s in solvers.items():
            total[k] += median_ms(extraction(v, reg, s), repeats)
    return total


def store_rule(path, ckpt, lambda_normal: float, solver: fj.StencilNewton, fit: dict):
    """Write ``ckpt`` to ``path`` (atomically) with the rule in its metadata: ``extraction`` (lambda,
    the solver's budget, tolerances and ``early_stop``, and the ``fit`` records) and ``lambda_normal``
    (which the evaluation, ``fusion-jax reconstruct`` and ``train.calibrate`` read). The rest of the
    metadata is the file's as it is now (another fit may have written its own key since ``ckpt`` was
    loaded)."""
    meta = current_metadata(path, ckpt)
    meta["lambda_normal"] = float(lambda_normal)
    meta["extraction"] = {
        "lambda_normal": float(lambda_normal),
        "max_steps": solver.max_steps,
        "cg_steps": solver.cg_steps,
        "rtol": solver.rtol,
        "atol": solver.atol,
        "early_stop": solver.early_stop,
        "fit": fit,
    }
    return save_checkpoint(path, jax.tree.map(np.asarray, ckpt.variables), meta)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m train.calibrate_extraction", description=__doc__.splitlines()[0]
    )
    p.add_argument("checkpoint")
    p.add_argument("--out", default=None, help="write here instead of updating the checkpoint in place")
    p.add_argument("--hololens", default="../shared/data/hololens/dvmvs_000")
    p.add_argument("--sevenscenes", default="../shared/data/7scenes/redkitchen_even500")
    p.add_argument("--unseen-network", action="append", default=[], metavar="CKPT")
    p.add_argument("--every", type=int, default=5, help="a keyframe every N frames")
    p.add_argument("--following", type=int, default=9, help="reference frames fused into each keyframe")
    p.add_argument("--holdout", type=float, default=0.3, help="train.calibrate_fusion's held-out tail")
    p.add_argument("--lambdas", default=",".join(f"{x:g}" for x in LAMBDAS))
    p.add_argument("--budgets", default=",".join(str(b) for b in BUDGETS))
    p.add_argument(
        "--cg-steps",
        type=int,
        default=fj.StencilNewton.cg_steps,
        help="CG steps per Newton system in every solve of the fit (StencilNewton.cg_steps)",
    )
    p.add_argument("--tie", type=float, default=TIE, help="L1-rel within which the cheaper rule wins")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per extraction (median)")
    p.add_argument("--report", default=None, help="also write the JSON report here")
    p.add_argument("--dry-run", action="store_true", help="fit and report, but do not write the checkpoint")
    args = p.parse_args(argv)

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    try:
        lambdas = tuple(float(x) for x in args.lambdas.split(","))
        budgets = tuple(int(x) for x in args.budgets.split(","))
        if (
            any(lam <= 0 for lam in lambdas)
            or any(b < 1 or b >= CONVERGED_STEPS for b in budgets)
            or args.cg_steps < 1
        ):
            raise ValueError
    except ValueError:
        print(
            f"python -m train.calibrate_extraction: error: --lambdas need positive weights, --budgets "
            f"step counts in 1..{CONVERGED_STEPS - 1} and --cg-steps a count >= 1",
            file=sys.stderr,
        )
        return 2
    t0 = time.perf_counter()
    record = provenance(command_line("train.calibrate_extraction", argv))  # the code as it starts
    try:
        ckpt, network, config, sources = load_inputs(args)
    except (CheckpointError, DataError, OSError) as e:
        print(f"python -m train.calibrate_extraction: error: {e}", file=sys.stderr)
        return 2
    volumes = fused_volumes(sources, config, network, args.every, args.following, args.holdout, log)
    grid = score_grid(volumes, config, lambdas, (*budgets, CONVERGED_STEPS), log, args.cg_steps)
    rows = candidates(grid, volumes)
    chosen = select(rows, args.tie)
    lam = chosen["lambda_normal"]
    solver = rule_solver(chosen, cg_steps=args.cg_steps)
    log(f"chosen: lambda {lam:g}, {chosen['max_steps']} steps, L1-rel {chosen['l1_rel']:.4f}")

    def at(lam_, steps):
        return next(r for r in rows if r["lambda_normal"] == lam_ and r["max_steps"] == steps)

    def reference(lam_):
        g = grid["lambdas"][lam_]["gd100"]["l1_rel"]
        return {
            "gd100": {
                "l1_rel": source_mean(g, volumes),
                "l1_rel_tail": source_mean(g, volumes, lambda v: v.tail),
            },
            "converged": at(lam_, CONVERGED_STEPS),
            "stencil_newton_100": at(lam_, 100) if 100 in budgets else None,
        }

    previous = network.lambda_normal
    times = timings(
        volumes,
        config,
        lam,
        {
            "rule": solver,
            "gd100": fj.PaperGD(),
            "converged": fj.StencilNewton(max_steps=CONVERGED_STEPS, cg_steps=args.cg_steps),
        },
        args.repeats,
    )
    fit = {
        "rule": {
            **chosen,
            "cg_steps": solver.cg_steps,
            "rtol": solver.rtol,
            "atol": solver.atol,
            "early_stop": solver.early_stop,
        },
        "score": "mean over sources of the keyframe mean L1-rel (extracted from the argmax vs GT)",
        "argmax": {
            "l1_rel": source_mean(grid["argmax"], volumes),
            "l1_rel_tail": source_mean(grid["argmax"], volumes, lambda v: v.tail),
        },
        "at_chosen_lambda": reference(lam),
        "at_previous_lambda": {"lambda_normal": previous, **reference(previous)}
        if previous in grid["lambdas"]
        else None,
        "time_ms": times,
        "time_vs_gd100": times["rule"] / times["gd100"],
        "converged_time_vs_gd100": times["converged"] / times["gd100"],
        "sources": [n for n, *_ in sources],
        "keyframes": {"all": len(volumes), "tail": sum(v.tail for v in volumes)},
        "every": args.every,
        "following": args.following,
        "lambdas": list(lambdas),
        "budgets": list(budgets),
        "converged_steps": CONVERGED_STEPS,
        "tie": args.tie,
    }
    log(json.dumps({k: fit[k] for k in ("rule", "argmax", "at_chosen_lambda", "time_vs_gd100")}, indent=1))
    report = {**record, **fit, "candidates": rows, "minutes": (time.perf_counter() - t0) / 60}
    if args.report:
        with atomic_file(args.report) as tmp:
            tmp.write_text(json.dumps(report, indent=1) + "\n")
    if not args.dry_run:
        stored = {k: fit[k] for k in ("argmax", "at_chosen_lambda", "time_vs_gd100", "sources", "keyframes")}
        stored.update(
            l1_rel=chosen["l1_rel"],
            previous_lambda_normal=previous,
            command=record["command"],
            commit=record.get("commit"),
        )
        out = store_rule(args.out or args.checkpoint, ckpt, lam, solver, stored)
        log(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

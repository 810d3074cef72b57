"""`python -m train.architecture_shapes [CKPT ...]`: write the parameter-shape table of the checkpoints'
architectures (fusion_jax/assets/architecture_shapes.json; default: the shipped checkpoint's).

Loading a checkpoint checks its parameters against the model's (``fusion_jax/network/_checkpoint.py``);
the table spares each process the trace of ``model.init`` that gives them. Its keys hold a digest of
the model's code, so rerun this after any change to it (a test fails until then).
"""

from __future__ import annotations

import argparse
import json
import sys

from fusion_jax.data import atomic_file
from fusion_jax.network import CheckpointError, load_checkpoint
from fusion_jax.network._checkpoint import (
    SHAPES_TABLE,
    architecture_args,
    architecture_key,
    traced_architecture_shapes,
)
from fusion_jax.network._predictor import DEFAULT_CHECKPOINT


def table(checkpoints) -> dict:
    """{architecture_key: {collection: {parameter path: shape}}} of each checkpoint's architecture, traced."""
    out = {}
    for path in checkpoints:
        args = architecture_args(load_checkpoint(path).metadata)
        shapes = traced_architecture_shapes(*args)
        out[architecture_key(*args)] = {c: {k: list(v) for k, v in s.items()} for c, s in shapes.items()}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m train.architecture_shapes", description=__doc__.splitlines()[0]
    )
    p.add_argument("checkpoints", nargs="*", default=[str(DEFAULT_CHECKPOINT)])
    p.add_argument("--out", default=str(SHAPES_TABLE))
    args = p.parse_args(argv)
    try:
        entries = table(args.checkpoints)
    except (CheckpointError, OSError) as e:
        print(f"python -m train.architecture_shapes: error: {e}", file=sys.stderr)
        return 2
    with atomic_file(args.out) as tmp:
        tmp.write_text(json.dumps(entries, indent=0, sort_keys=True) + "\n")
    print(f"wrote {args.out}: {len(entries)} architecture(s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

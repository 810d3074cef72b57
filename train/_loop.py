"""The training loop: model/optimiser state, a data-parallel jitted step, orbax checkpoints, validation.

Data parallel over every device of the run: one host's, or under ``jax.distributed`` (train/_distributed.py)
all processes' together. Each process builds only its rows of every global batch (``Trainer.local_rows``)
and the global array is assembled from them (``jax.make_array_from_process_local_data``); the state is
replicated, so every process steps the same parameters. Orbax writes each checkpoint once,
collectively (every process calls save; each array's data is written by one of them, behind orbax's own
barriers); the log, ``latest.msgpack`` and the export are written by process 0 alone.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import sys
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P
from tqdm import tqdm

from fusion_jax import FusionConfig, bin_depths, depth_to_bin
from fusion_jax.network import (
    DepthPriorNet,
    balanced_bce_loss,
    load_efficientnet_lite0,
    load_torchvision_resnet,
    normal_loss,
    ordinal_loss,
    ordinal_loss_per_pixel,
    save_checkpoint,
)

from ._data import BatchSampler, Prefetcher, Source, validation_batches


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    steps: int = 1000
    batch_size: int = 4
    lr: float = 1e-3
    encoder_lr_scale: float = 0.3
    warmup_steps: int = 50
    weight_decay: float = 1e-4
    normal_weight: float = 5.0
    boundary_weight: float = 2.0
    seed: int = 0
    ckpt_every: int = 100
    val_every: int = 0  # 0 = once per epoch
    log_every: int = 10
    stop_at: int | None = None  # stop (as if killed) after this step, keeping checkpoints
    # Depth targets for a camera of this focal length in pixels (train/_data.py); None = metric as is.
    canonical_focal: float | None = None


def make_model(backbone: str, num_bins: int, bottleneck: int, decoder: tuple[int, int, int]) -> DepthPriorNet:
    return DepthPriorNet(
        backbone=backbone, num_bins=num_bins, bottleneck_features=bottleneck, decoder_features=decoder
    )


def init_variables(model: DepthPriorNet, config: FusionConfig, seed: int, pretrained: str | None) -> dict:
    """Random init, then the ImageNet encoder weights from ``pretrained`` (.npz/.pth) if given."""
    x = jnp.zeros((1, config.height, config.width, 3), jnp.float32)
    variables = jax.jit(lambda k: model.init(k, x))(jax.random.PRNGKey(seed))
    variables = {"params": variables["params"], "batch_stats": variables["batch_stats"]}
    if pretrained:
        if model.backbone == "efficientnet_lite0":
            variables = load_efficientnet_lite0(variables, pretrained)
        else:
            variables = load_torchvision_resnet(variables, pretrained, model.backbone)
        variables = jax.tree.map(jnp.asarray, variables)
    return variables


def make_optimizer(tc: TrainConfig, params) -> optax.GradientTransformation:
    """AdamW with linear warm-up and cosine decay (to 1% of the peak); the encoder at a scaled rate."""

    def sched(scale):
        return optax.warmup_cosine_decay_schedule(
            0.0,
            tc.lr * scale,
            max(tc.warmup_steps, 1),
            max(tc.steps, tc.warmup_steps + 1),
            tc.lr * scale * 0.01,
        )

    labels = {k: ("encoder" if k == "encoder" else "head") for k in params}
    return optax.chain(
        optax.clip_by_global_norm(1.0),
        optax.multi_transform(
            {
                "encoder": optax.adamw(sched(tc.encoder_lr_scale), weight_decay=tc.weight_decay),
                "head": optax.adamw(sched(1.0), weight_decay=tc.weight_decay),
            },
            labels,
        ),
    )


def compute_losses(model, config: FusionConfig, tc: TrainConfig, params, batch_stats, batch, train: bool):
    out, upd = model.apply(
        {"params": params, "batch_stats": batch_stats}, batch["image"], train=train, mutable=["batch_stats"]
    )
    depth = batch["depth"]
    valid = depth > 0
    target = depth_to_bin(depth, config)
    nvalid = jnp.sum(batch["normals"] ** 2, axis=-1) > 0.25
    l_ord = ordinal_loss(out["logits"], target, valid)
    l_nor = normal_loss(out["normals"], batch["normals"], nvalid)
    l_bnd = balanced_bce_loss(out["boundary_logits"], batch["boundaries"], valid)
    total = l_ord + tc.normal_weight * l_nor + tc.boundary_weight * l_bnd
    return total, (
        {"loss": total, "ordinal": l_ord, "normal": l_nor, "boundary": l_bnd},
        upd["batch_stats"],
        out,
    )


class TrainInterrupted(Exception):
    """Ctrl-C during training, after the last completed step was checkpointed (``run``)."""

    def __init__(self, step: int, workdir: Path):
        super().__init__(f"interrupted at step {step}; checkpoint saved in {workdir}; resume with --resume")
        self.step, self.workdir = step, workdir


class TrainError(ValueError):
    """A run that cannot start (bad batch size for the devices, existing checkpoints without --resume)."""


class Trainer:
    """Holds the model, optimiser, mesh and jitted steps for one run."""

    def __init__(
        self, model: DepthPriorNet, config: FusionConfig, tc: TrainConfig, variables: dict, devices=None
    ):
        self.model, self.config, self.tc = model, config, tc
        devices = list(jax.devices() if devices is None else devices)
        # Data parallel: one mesh axis "batch" over all devices; batches sharded, state replicated.
        self.mesh = Mesh(np.array(devices), ("batch",))
        self.replicated = NamedSharding(self.mesh, P())
        self.batch_sharding = NamedSharding(self.mesh, P("batch"))
        n = len(devices)
        if tc.batch_size % n:
            raise TrainError(f"batch size {tc.batch_size} is not divisible by the {n} devices")
        # This process's rows of a global batch: those its devices hold (contiguous, as make_array_from_
        # process_local_data wants them). One process: all rows.
        spans = sorted(
            (i.start or 0, i.stop or tc.batch_size)
            for (i,) in self.batch_sharding.addressable_devices_indices_map((tc.batch_size,)).values()
        )
        self.local_rows = slice(spans[0][0], spans[-1][1])
        # Host copies: the step donates its input buffers, so never alias the caller's arrays.
        variables = jax.tree.map(lambda a: np.array(a, copy=True), variables)
        self.tx = make_optimizer(tc, variables["params"])
        state = {
            "step": jnp.zeros((), jnp.int32),
            "params": variables["params"],
            "batch_stats": variables["batch_stats"],
            "opt_state": self.tx.init(variables["params"]),
        }
        self.initial_state = jax.tree.map(lambda a: np.array(a, copy=True), state)
        self.state = jax.device_put(state, self.replicated)

        def train_step(state, batch):
            grad_fn = jax.value_and_grad(
                lambda p: compute_losses(model, config, tc, p, state["batch_stats"], batch, True),
                has_aux=True,
            )
            (_, (metrics, new_bs, _)), grads = grad_fn(state["params"])
            updates, opt_state = self.tx.update(grads, state["opt_state"], state["params"])
            params = optax.apply_updates(state["params"], updates)
            new = {"step": state["step"] + 1, "params": params, "batch_stats": new_bs, "opt_state": opt_state}
            return new, metrics

        self.train_step = jax.jit(
            train_step,
            in_shardings=(self.replicated, self.batch_sharding),
            out_shardings=(self.replicated, self.replicated),
            donate_argnums=(0,),
        )
        centres = bin_depths(config)

        def eval_step(params, batch_stats, batch):
            out = model.apply({"params": params, "batch_stats": batch_stats}, batch["image"], train=False)
            depth = batch["depth"]
            valid = depth > 0
            vf = valid.astype(jnp.float32)
            cnt = jnp.maximum(vf.sum((1, 2)), 1.0)
            ordl = (ordinal_loss_per_pixel(out["logits"], depth_to_bin(depth, config)) * vf).sum((1, 2)) / cnt
            p = jax.nn.softmax(out["logits"], -1)
            safe = jnp.where(valid, depth, 1.0)
            expd = p @ centres
            argd = centres[jnp.argmax(out["logits"], -1)]
            rel_e = (jnp.abs(expd - safe) / safe * vf).sum((1, 2)) / cnt
            rel_a = (jnp.abs(argd - safe) / safe * vf).sum((1, 2)) / cnt
            nv = (jnp.sum(batch["normals"] ** 2, -1) > 0.25).astype(jnp.float32)
            cos = jnp.clip(jnp.sum(out["normals"] * batch["normals"], -1), -1.0, 1.0)
            ang = (jnp.degrees(jnp.arccos(cos)) * nv).sum((1, 2)) / jnp.maximum(nv.sum((1, 2)), 1.0)
            return {
                "ordinal": ordl,
                "l1_rel_expected": rel_e,
                "l1_rel_argmax": rel_a,
                "normal_angle_deg": ang,
            }

        self.eval_step = jax.jit(
            eval_step,
            in_shardings=(self.replicated, self.replicated, self.batch_sharding),
            out_shardings=self.replicated,
        )

    @property
    def step(self) -> int:
        return int(self.state["step"])

    def reset(self) -> None:
        """Back to the initial state (as a fresh process would start)."""
        self.state = jax.device_put(self.initial_state, self.replicated)

    def put_batch(self, batch: dict[str, np.ndarray]):
        """The global batch from this process's rows of it (``local_rows``; all rows on one process)."""
        return {
            k: jax.make_array_from_process_local_data(
                self.batch_sharding, v, (self.tc.batch_size, *v.shape[1:])
            )
            for k, v in batch.items()
        }

    def validate(self, sources: list[Source]) -> dict[str, float]:
        """Mean over held-out frames of per-image ordinal loss, L1-rel (expected/argmax), normal angle."""
        sums: dict[str, float] = {}
        n_total = 0
        batches = validation_batches(sources, self.tc.batch_size, self.tc.canonical_focal, self.local_rows)
        for batch, n in batches:
            m = self.eval_step(self.state["params"], self.state["batch_stats"], self.put_batch(batch))
            for k, v in m.items():
                sums[k] = sums.get(k, 0.0) + float(np.asarray(v)[:n].sum())
            n_total += n
        return {k: v / max(n_total, 1) for k, v in sums.items()} | {"frames": n_total}


def constant_prior_l1_rel(sources: list[Source], hist: np.ndarray, config: FusionConfig) -> float:
    """Validation L1-rel of the constant-prior baseline (expected depth of the training histogram)."""
    d_hat = float(np.asarray(hist) @ np.asarray(bin_depths(config)))
    vals = []
    for s in sources:
        for d in s.val.depths:
            v = d > 0
            if v.any():
                vals.append(float(np.mean(np.abs(d_hat - d[v]) / d[v])))
    return float(np.mean(vals)) if vals else float("nan")


def checkpoint_manager(workdir: Path, tc: TrainConfig) -> ocp.CheckpointManager:
    opts = ocp.CheckpointManagerOptions(max_to_keep=3, create=True, enable_async_checkpointing=False)
    return ocp.CheckpointManager(Path(workdir).absolute() / "ckpt", options=opts)


def restore_latest(trainer: Trainer, mngr: ocp.CheckpointManager) -> int | None:
    step = mngr.latest_step()
    if step is None:
        return None
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, trainer.state)
    restored = mngr.restore(step, args=ocp.args.StandardRestore(abstract))
    trainer.state = jax.device_put(restored, trainer.replicated)
    return step


def export(trainer: Trainer, path: Path, metadata: dict) -> Path:
    """Write the single-file checkpoint (params + batch_stats + metadata) of the current state."""
    variables = {
        "params": jax.device_get(trainer.state["params"]),
        "batch_stats": jax.device_get(trainer.state["batch_stats"]),
    }
    return save_checkpoint(path, variables, metadata | {"steps": trainer.step})


def run(
    trainer: Trainer,
    sources: list[Source],
    workdir: Path,
    *,
    resume: bool,
    metadata: dict,
    export_path: Path | None,
    progress: bool = True,
    stop_at: int | None = None,
) -> dict:
    """Train to tc.steps (or stop early after step stop_at / tc.stop_at, as if interrupted), checkpointing
    every tc.ckpt_every steps; returns a summary. With ``resume`` the latest checkpoint in workdir is
    restored first and training continues at its step with the same batches."""
    tc = trainer.tc
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    mngr = checkpoint_manager(workdir, tc)
    if mngr.latest_step() is not None and not resume:
        raise TrainError(f"{workdir} already holds checkpoints; pass --resume or use another --workdir")
    start = (restore_latest(trainer, mngr) or 0) if resume else 0
    sampler = BatchSampler(
        sources, tc.batch_size, tc.seed, canonical_focal=tc.canonical_focal, rows=trainer.local_rows
    )
    # Under jax.distributed every process runs this loop (the steps and orbax's saves are collective);
    # the files beside the checkpoints are process 0's.
    lead = jax.process_index() == 0
    steps_per_epoch = max(1, -(-sampler.num_train_frames // tc.batch_size))
    val_every = tc.val_every or steps_per_epoch
    stop_at = tc.stop_at if stop_at is None else stop_at
    stop = tc.steps if stop_at is None else min(stop_at, tc.steps)
    log_path = workdir / "metrics.jsonl"
    history: list[dict] = []
    last_val: dict = metadata.get("validation", {})
    bar = tqdm(
        total=stop,
        initial=start,
        disable=not (progress and lead),
        file=sys.stderr,
        mininterval=5.0,
        dynamic_ncols=True,
    )
    t0, imgs, last = time.time(), 0, None
    t_start = time.time()

    def save(step):
        mngr.save(step, args=ocp.args.StandardSave(trainer.state), force=True)
        mngr.wait_until_finished()
        if lead:
            export(
                trainer,
                workdir / "latest.msgpack",
                metadata | {"validation": last_val, "wall_time_s": time.time() - t_start},
            )

    loader = Prefetcher(sampler, start, stop)
    # Ctrl-C is deferred to the end of the step: the step donates the state's buffers, so an interrupt
    # inside it would leave no state to checkpoint. The handler only notes it; the loop raises it.
    interrupted: list[int] = []
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGINT, lambda signum, frame: interrupted.append(signum))
    try:
        for step, batch in loader:
            trainer.state, metrics = trainer.train_step(trainer.state, trainer.put_batch(batch))
            if interrupted:
                raise KeyboardInterrupt
            imgs += tc.batch_size
            done = step + 1
            if done % tc.log_every == 0 or done == stop:
                last = {k: float(v) for k, v in jax.device_get(metrics).items()}
                if not all(np.isfinite(v) for v in last.values()):
                    raise FloatingPointError(f"non-finite loss at step {done}: {last}")
                rate = imgs / max(time.time() - t0, 1e-9)
                t0, imgs = time.time(), 0
                bar.set_postfix(loss=f"{last['loss']:.3f}", img_s=f"{rate:.2f}")
                rec = {"step": done, **last, "images_per_s": rate, "time": time.time()}
                history.append(rec)
                if lead:
                    with open(log_path, "a") as f:
                        f.write(json.dumps(rec) + "\n")
                if not progress and lead:
                    print(json.dumps(rec), flush=True)
            bar.update(1)
            if done % val_every == 0 or done == stop:
                last_val = trainer.validate(sources) | {"step": done}
                if lead:
                    with open(log_path, "a") as f:
                        f.write(json.dumps({"validation": last_val}) + "\n")
                    tqdm.write(f"step {done} validation {json.dumps(last_val)}", file=sys.stderr)
            if done % tc.ckpt_every == 0 or done == stop:
                save(done)
    except KeyboardInterrupt:
        # Keep the work done: checkpoint the last completed step (a step is applied whole or not at all),
        # then tell the CLI, which says how to resume.
        loader.close()
        bar.close()
        if mngr.latest_step() != trainer.step:
            save(trainer.step)
        mngr.close()
        raise TrainInterrupted(trainer.step, workdir) from None
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
        loader.close()
        bar.close()
    if mngr.latest_step() != trainer.step:
        save(trainer.step)
    summary = {"step": trainer.step, "last_metrics": last, "validation": last_val}
    if export_path is not None and trainer.step >= tc.steps and lead:
        export(
            trainer,
            Path(export_path),
            metadata | {"validation": last_val, "wall_time_s": time.time() - t_start},
        )
        summary["exported"] = str(export_path)
    mngr.close()
    return summary

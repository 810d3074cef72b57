"""Training loop: resume equals an uninterrupted run, export round trip, data parallelism, CLI errors."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest
from _networks import random_variables
from _suite import sigint_for_children, suite_env

from fusion_jax import FusionConfig
from fusion_jax.network import PriorNetwork, load_checkpoint, save_checkpoint
from train._cli import main
from train._data import SourceSpec, load_source
from train._loop import TrainConfig, Trainer, TrainError, make_model, run

ROOT = Path(__file__).resolve().parents[1]
CFG = FusionConfig(num_bins=16, width=32, height=24)
META = {
    "backbone": "tiny",
    "num_bins": 16,
    "bottleneck_features": 8,
    "decoder_features": [8, 8, 8],
    "min_depth": 0.1,
    "max_depth": 12.0,
    "width": 32,
    "height": 24,
    "mean_bin_histogram": [1 / 16] * 16,
}


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("synth")
    sources = [load_source(SourceSpec("synthetic", "2", 1.0), CFG, synthetic_dir=d, synthetic_frames=5)]
    model = make_model("tiny", 16, 8, (8, 8, 8))
    tc = TrainConfig(steps=6, batch_size=2, lr=1e-2, warmup_steps=2, ckpt_every=2, val_every=100, log_every=1)
    # Not init_variables (its compiled model.init takes ~20 s here, see _networks.py): the CLI tests
    # below run it in their subprocesses.
    trainer = Trainer(model, CFG, tc, random_variables(model, (1, CFG.height, CFG.width, 3)))
    return trainer, sources


def _leaves(state):
    return [np.asarray(x) for x in jax.tree.leaves(jax.device_get(state))]


@pytest.mark.slow
def test_resume_matches_uninterrupted_run_and_export(setup, tmp_path):
    trainer, sources = setup
    trainer.reset()
    full = run(
        trainer,
        sources,
        tmp_path / "a",
        resume=False,
        metadata=META,
        export_path=tmp_path / "a.msgpack",
        progress=False,
    )
    assert full["step"] == 6 and np.isfinite(full["last_metrics"]["loss"])
    want = _leaves(trainer.state)

    trainer.reset()
    part = run(
        trainer,
        sources,
        tmp_path / "b",
        resume=False,
        metadata=META,
        export_path=None,
        progress=False,
        stop_at=3,
    )  # "killed" after step 3; last checkpoint at 3
    assert part["step"] == 3
    trainer.reset()  # a fresh process starts from scratch ...
    with pytest.raises(TrainError, match="--resume"):
        run(trainer, sources, tmp_path / "b", resume=False, metadata=META, export_path=None, progress=False)
    res = run(trainer, sources, tmp_path / "b", resume=True, metadata=META, export_path=None, progress=False)
    assert res["step"] == 6
    got = _leaves(trainer.state)
    assert len(got) == len(want)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    assert res["last_metrics"]["loss"] == pytest.approx(full["last_metrics"]["loss"], rel=1e-5)
    losses = [json.loads(line) for line in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in losses if "step" in r and "loss" in r] == [1, 2, 3, 4, 5, 6]
    val = [r["validation"] for r in losses if "validation" in r][-1]
    assert set(val) >= {"ordinal", "l1_rel_expected", "l1_rel_argmax", "normal_angle_deg"}
    assert val["frames"] == 2 and all(np.isfinite(v) for v in val.values())

    # The exported single file loads, reproduces the trained parameters and predicts.
    ck = load_checkpoint(tmp_path / "a.msgpack", expected={"backbone": "tiny"})
    assert ck.metadata["steps"] == 6 and ck.metadata["validation"]["step"] == 6
    np.testing.assert_array_equal(
        ck.variables["params"]["depth_head"]["bias"],
        np.asarray(jax.device_get(trainer.state["params"]["depth_head"]["bias"])),
    )
    prior = PriorNetwork.from_checkpoint(tmp_path / "a.msgpack").predict(
        np.full((24, 32, 3), 0.5, np.float32)
    )
    np.testing.assert_allclose(np.asarray(prior.probabilities.sum(-1)), 1.0, atol=1e-5)


SHARDING_SCRIPT = textwrap.dedent(
    """
    import json, jax, numpy as np
    from fusion_jax import FusionConfig
    from train._data import BatchSampler, SourceSpec, load_source
    from train._loop import TrainConfig, Trainer, make_model
    from _networks import random_variables
    assert len(jax.devices()) == 2, jax.devices()
    cfg = FusionConfig(num_bins=16, width=32, height=24)
    src = [load_source(SourceSpec("synthetic", "1", 1.0), cfg, synthetic_dir=SYNTH, synthetic_frames=4)]
    model = make_model("tiny", 16, 8, (8, 8, 8))
    tc = TrainConfig(steps=3, batch_size=4, lr=1e-2, warmup_steps=1)
    v = random_variables(model, (1, 24, 32, 3))  # no compiled model.init (tests/_networks.py)
    sampler = BatchSampler(src, 4, 0)
    out = {}
    for n in (1, 2):
        tr = Trainer(model, cfg, tc, v, devices=jax.devices()[:n])
        losses = []
        for step in range(3):
            tr.state, m = tr.train_step(tr.state, tr.put_batch(sampler.batch(step)))
            losses.append(float(m["loss"]))
        if n == 2:
            assert len(tr.state["params"]["depth_head"]["bias"].sharding.device_set) == 2
        out[n] = {"losses": losses, "bias": np.asarray(tr.state["params"]["depth_head"]["bias"]).tolist()}
    print(json.dumps(out))
    """
)


@pytest.mark.slow
def test_data_parallel_loss_equals_single_device(tmp_path):
    env = suite_env(xla_flags="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "tests"), env.get("PYTHONPATH", "")])
    code = f"SYNTH = {str(tmp_path)!r}\n" + SHARDING_SCRIPT
    r = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    np.testing.assert_allclose(out["2"]["losses"], out["1"]["losses"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(out["2"]["bias"], out["1"]["bias"], rtol=1e-4, atol=1e-5)
    assert out["1"]["losses"][0] != out["1"]["losses"][2]  # it trained


def _one_line_error(capsys, argv, match):
    code = None
    try:
        code = main(argv)
    except SystemExit as e:  # argparse misuse
        code = e.code
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1, err
    assert match in err, err
    return err


def test_cli_errors(capsys, tmp_path):
    _one_line_error(capsys, [], "--data")
    _one_line_error(capsys, ["--data", "tum:/x"], "KIND:ARG")
    _one_line_error(capsys, ["--data", "synthetic:2", "--steps", "0"], "--steps must be >= 1")
    _one_line_error(capsys, ["--data", "synthetic:2", "--backbone", "vgg"], "invalid choice")
    empty = tmp_path / "empty_scene"
    empty.mkdir()
    err = _one_line_error(
        capsys, ["--data", f"7scenes:{empty}", "--workdir", str(tmp_path / "w")], str(empty)
    )
    assert "no frame-XXXXXX.color" in err
    (tmp_path / "nodepth").mkdir()
    (tmp_path / "nodepth" / "frame-000000.color.png").write_bytes(b"")
    err = _one_line_error(capsys, ["--data", f"7scenes:{tmp_path / 'nodepth'}"], "depth")
    _one_line_error(capsys, ["--data", f"7scenes:{tmp_path / 'tum' / 'fr1'}"], "evaluation only")
    _one_line_error(capsys, ["--data", "synthetic:1", "--pretrained", str(tmp_path / "w.npz")], "not found")


def test_cli_entry_point_exit_code(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "train", "--data", f"scannet:{tmp_path / 'missing'}"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "missing" in r.stderr


def test_cli_init_from_checks_architecture(setup, capsys, tmp_path):
    trainer, _ = setup
    init = trainer.initial_state
    path = save_checkpoint(
        tmp_path / "tiny.msgpack", {"params": init["params"], "batch_stats": init["batch_stats"]}, META
    )
    common = [
        "--data",
        "synthetic:1",
        "--width",
        "32",
        "--height",
        "24",
        "--num-bins",
        "16",
        "--synthetic-dir",
        str(tmp_path / "s"),
        "--synthetic-frames",
        "2",
        "--workdir",
        str(tmp_path / "w"),
    ]
    _one_line_error(capsys, [*common, "--init-from", str(tmp_path / "none.msgpack")], "checkpoint not found")
    _one_line_error(
        capsys,
        [*common, "--init-from", str(path), "--pretrained", "none"],
        "backbone tiny in file, efficientnet_lite0 expected",
    )
    _one_line_error(
        capsys,
        [*common, "--init-from", str(path), "--backbone", "tiny", "--bottleneck-features", "8"],
        "decoder_features (8, 8, 8) in file, (64, 32, 16) expected",
    )


@pytest.mark.slow
def test_cli_ctrl_c_saves_a_checkpoint_and_says_how_to_resume(tmp_path):
    import signal
    import time

    workdir = tmp_path / "w"
    cmd = [
        sys.executable, "-m", "train", "--data", "synthetic:2", "--synthetic-dir", str(tmp_path / "s"),
        "--synthetic-frames", "4", "--backbone", "tiny", "--bottleneck-features", "8", "--decoder-features",
        "8,8,8", "--width", "32", "--height", "24", "--num-bins", "16", "--steps", "100000", "--batch-size",
        "2", "--ckpt-every", "100000", "--val-every", "100000", "--log-every", "1", "--no-progress",
        "--workdir", str(workdir),
    ]  # fmt: skip
    with sigint_for_children():
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    line = ""
    while '"step": 3' not in line and time.time() < deadline:  # a few steps done (JSON log lines)
        line = proc.stdout.readline()
        if not line and proc.poll() is not None:
            break
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    last = err.strip().splitlines()[-1]
    assert "interrupted at step" in last and "resume with --resume" in last, last
    assert "Traceback" not in err
    step = int(last.split("interrupted at step ")[1].split(";")[0])
    assert step >= 3
    assert (workdir / "latest.msgpack").is_file()
    assert load_checkpoint(workdir / "latest.msgpack").metadata["backbone"] == "tiny"

"""`python -m train` under jax.distributed: two real local processes (CPU collectives over gloo) train the
same parameters as one process on the same global batches, checkpoint once and resume; flag misuse."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from fusion_jax.network import load_checkpoint
from train._cli import main

ROOT = Path(__file__).resolve().parents[1]
ENV_VARS = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _arguments(tmp_path: Path, workdir: str, *extra: str) -> list[str]:
    """``python -m train``'s arguments of one run (a tiny network, 2 steps of a batch of 2)."""
    return [
        "--data", "synthetic:1", "--synthetic-dir", str(tmp_path / "synth"),
        "--synthetic-frames", "4", "--backbone", "tiny", "--bottleneck-features", "8", "--decoder-features",
        "8,8,8", "--width", "32", "--height", "24", "--num-bins", "16", "--pretrained", "none",
        "--steps", "2", "--batch-size", "2", "--lr", "1e-2", "--warmup-steps", "1", "--val-every", "100000",
        "--log-every", "1", "--no-progress", "--workdir", str(tmp_path / workdir),
        "--export", str(tmp_path / f"{workdir}.msgpack"), *extra,
    ]  # fmt: skip


def _command(tmp_path: Path, workdir: str, *extra: str) -> list[str]:
    return [sys.executable, "-m", "train", *_arguments(tmp_path, workdir, *extra)]


def _finish(procs: list[subprocess.Popen]) -> list[str]:
    """Each process's stdout once all have exited 0 (on a failure: its stderr; the others are stopped)."""
    outs = []
    try:
        for p in procs:
            out, err = p.communicate(timeout=300)
            assert p.returncode == 0, err[-3000:]
            outs.append(out)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    return outs


def _two_processes(tmp_path: Path, *extra: str) -> list[str]:
    """Processes 0 and 1 of one run: process 0 told by flags, process 1 by the environment."""
    address = f"127.0.0.1:{_free_port()}"
    flags = ["--coordinator-address", address, "--num-processes", "2", "--process-id", "0"]
    env = dict(os.environ, JAX_COORDINATOR_ADDRESS=address, JAX_NUM_PROCESSES="2", JAX_PROCESS_ID="1")
    procs = [
        subprocess.Popen(
            _command(tmp_path, "two", *flags, *extra), cwd=ROOT, stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True,
        ),
        subprocess.Popen(
            _command(tmp_path, "two", *extra), cwd=ROOT, env=env, stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True,
        ),
    ]  # fmt: skip
    return _finish(procs)


@pytest.mark.slow
def test_two_processes_train_and_resume_like_one(tmp_path, monkeypatch, capsys):
    # Two processes (one example each): stopped after step 1 (as if killed), then resumed from their
    # orbax checkpoint to step 2. One process: 2 steps of the global batch of 2, run here (the same
    # command line and compiler settings; a fifth process would only add its start-up).
    first = _two_processes(tmp_path, "--stop-at", "1")
    assert [json.loads(o.strip().splitlines()[-1])["step"] for o in first] == [1, 1]
    assert sorted(p.name for p in (tmp_path / "two" / "ckpt").iterdir()) == ["1"]
    resumed = _two_processes(tmp_path, "--resume")
    for var in ENV_VARS:
        monkeypatch.delenv(var, raising=False)
    monkeypatch.chdir(ROOT)
    capsys.readouterr()
    assert main(_arguments(tmp_path / "one_run", "one")) == 0
    single = capsys.readouterr().out

    # Process 0 exports and logs; process 1 only reports.
    summaries = [json.loads(o.strip().splitlines()[-1]) for o in resumed]
    assert [s["step"] for s in summaries] == [2, 2]
    assert "exported" in summaries[0] and "exported" not in summaries[1]
    assert summaries[0]["last_metrics"] == summaries[1]["last_metrics"]
    log = [json.loads(x) for x in (tmp_path / "two" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log if "loss" in r] == [1, 2]  # one line per step, not one per process
    assert sorted(p.name for p in (tmp_path / "two" / "ckpt").iterdir()) == ["1", "2"]

    want = load_checkpoint(tmp_path / "one_run" / "one.msgpack")
    got = load_checkpoint(tmp_path / "two.msgpack")
    assert got.metadata["processes"] == 2 and want.metadata["processes"] == 1 and got.metadata["steps"] == 2
    a, b = (np.concatenate([np.ravel(x) for x in jax.tree.leaves(c.variables)]) for c in (got, want))
    assert a.size == b.size > 10_000
    # Equal to float rounding (the all-reduce sums the two halves of the batch in another order). Adam
    # divides each gradient by its own magnitude, so where one is near its eps (1e-8) that rounding moves
    # the step by a visible part of the learning rate (1e-2): a few weights of a few thousand, never more.
    off = np.abs(a - b) > 1e-5 + 1e-4 * np.abs(b)
    assert off.mean() < 1e-3, (off.sum(), np.abs(a - b).max())
    np.testing.assert_allclose(a, b, atol=0.05 * 1e-2)
    # It trained: the loss of step 1 is not that of step 2 (same numbers in both runs).
    single_log = [json.loads(x) for x in (tmp_path / "one_run" / "one" / "metrics.jsonl").open()]
    single_losses = [r["loss"] for r in single_log if "loss" in r]
    assert single_losses[0] != single_losses[1]
    np.testing.assert_allclose([r["loss"] for r in log if "loss" in r], single_losses, rtol=1e-5)
    assert json.loads(single.strip().splitlines()[-1])["step"] == 2


@pytest.mark.parametrize(
    "argv, env, match",
    [
        (["--num-processes", "2"], {},
         "needs --coordinator-address (or JAX_COORDINATOR_ADDRESS) and --process-id (or JAX_PROCESS_ID)"),
        (["--coordinator-address", "127.0.0.1:1", "--num-processes", "2", "--process-id", "2"], {},
         "--process-id must be in 0 .. 1 for 2 processes, got 2"),
        (["--coordinator-address", "nohost", "--num-processes", "2", "--process-id", "0"], {},
         "--coordinator-address must be HOST:PORT, got 'nohost'"),
        ([], {"JAX_NUM_PROCESSES": "two"}, "JAX_NUM_PROCESSES must be an integer, got 'two'"),
        (["--num-processes", "0"], {}, "--num-processes must be >= 1, got 0"),
    ],
)  # fmt: skip
def test_distributed_flag_errors(argv, env, match, monkeypatch, capsys):
    for var in ENV_VARS:
        monkeypatch.delenv(var, raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    with pytest.raises(SystemExit) as e:
        main(["--data", "synthetic:1", *argv])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err, err

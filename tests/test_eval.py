"""The evaluation: metrics against hand-computed values, and the CLI end to end on files it reads."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from _suite import sigint_for_children

from eval.cli import main
from eval.metrics import average_metrics, depth_metrics, error_sums, pooled_metrics
from eval.provenance import missing_provenance
from fusion_jax.data import write_synthetic_sequence

ROOT = Path(__file__).resolve().parents[1]


def test_metrics_against_hand_computed_values():
    gt = np.array([[1.0, 2.0], [4.0, 0.0]])  # 0 = missing: ignored
    pred = np.array([[1.5, 2.0], [3.0, 7.0]])
    m = depth_metrics(pred, gt)
    assert m["l1_rel"] == pytest.approx((0.5 / 1 + 0 + 1 / 4) / 3)
    assert m["l2_rel"] == pytest.approx((0.25 / 1 + 0 + 1 / 4) / 3)
    assert m["rmse"] == pytest.approx(np.sqrt((0.25 + 0 + 1) / 3))
    assert m["delta1"] == pytest.approx(1 / 3)  # ratios 1.5 and 4/3 exceed 1.25, 2/2 passes
    assert m["rmse_log"] == pytest.approx(np.sqrt((np.log(1.5) ** 2 + 0 + np.log(0.75) ** 2) / 3))
    # Depths beyond 12 m in the ground truth are not evaluated either.
    assert depth_metrics(np.ones((1, 2)), np.array([[1.0, 13.0]]))["l1_rel"] == 0.0
    # Keyframe averaging vs pixel pooling.
    a, b = (np.full((1, 1), 2.0), np.full((1, 1), 1.0)), (np.full((1, 3), 1.0), np.full((1, 3), 1.0))
    avg = average_metrics([depth_metrics(*a), depth_metrics(*b)])
    pooled = pooled_metrics([error_sums(*a), error_sums(*b)])
    assert avg["l1_rel"] == pytest.approx(0.5) and pooled["l1_rel"] == pytest.approx(0.25)


@pytest.fixture(scope="module")
def tiny_sequence(tmp_path_factory):
    return write_synthetic_sequence(tmp_path_factory.mktemp("seq") / "tiny", seed=11, num_frames=4)


def run_cli(*args, cwd=ROOT, env=None):
    return subprocess.run(
        [sys.executable, "-m", "eval", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=900
    )


def retime_like_a_complete_tum_sequence(seq: Path) -> None:
    """Make RGB frame 1 lose its depth in the one-to-one association, as a few frames of every complete
    TUM sequence do: the sensor dropped depth frame 2 and depth frame 1 came late, 15.5 ms before RGB
    frame 2 (and 17.8 ms after RGB frame 1), so associate.py gives it to RGB frame 2."""
    rgb = [line.split() for line in (seq / "rgb.txt").read_text().splitlines() if not line.startswith("#")]
    lines = [line for line in (seq / "depth.txt").read_text().splitlines() if not line.startswith("#")]
    depth = [line.split() for line in lines]
    depth[1][0] = f"{float(rgb[2][0]) - 0.0155:.6f}"
    del depth[2]
    (seq / "depth.txt").write_text("\n".join(" ".join(d) for d in depth) + "\n")


@pytest.mark.slow
def test_eval_cli_end_to_end(tiny_sequence, tmp_path):
    import shutil

    seq = tmp_path / "tiny"
    shutil.copytree(tiny_sequence, seq)
    retime_like_a_complete_tum_sequence(seq)
    out = tmp_path / "results_NaN"  # a string holding "NaN" survives the JSON (only numbers become null)
    # The temporary folder of a killed run (its pid is gone) is removed; a live one's would be kept.
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    stale = out / f".tiny.tmp-{int(dead.stdout)}-abc123"
    stale.mkdir(parents=True)
    # A quarter of the paper's resolution, and the suite's compiler (conftest.py) like the unit tests:
    # the CLI's contract depends on neither. On a 2-core AMD EPYC the command took 27 s alone on a
    # 4-frame scene, against 45 s at 128x96 with XLA's optimisations on (mostly compiling programs that
    # run once).
    r = run_cli(
        "--path", str(seq), "--out", str(out), "--no-progress", "--resolution", "64x48", "--record",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    folder = out / "tiny"
    assert f"results in {folder}/" in r.stdout
    assert "RGB frames dropped: 1 with no depth frame" in r.stdout.strip().splitlines()[-1]
    assert not stale.exists()
    assert (folder.stat().st_mode & 0o777) == 0o755
    metrics = json.loads((folder / "metrics.json").read_text())
    assert metrics["dropped"] == {"no_depth": 1, "no_pose": 0}
    for table, rows in {
        "fusion": ("network", "photometric", "fused", "constant"),
        "regularisation": ("none", "smoothing", "tv", "normals"),
        "warping": ("off", "on"),
    }.items():
        for row in rows:
            m = metrics[table][row]
            assert set(m) >= {"l1_rel", "l2_rel", "rmse", "delta1", "rmse_log", "keyframes", "failed"}
            assert set(m) >= {"nll", "nll_kde", "ece", "coverage50", "coverage90", "ause_l1_rel"}
            assert m["keyframes"] == metrics["keyframes"] and m["failed"] == 0
            per = [k["rows"][f"{table}/{row}"] for k in metrics["per_keyframe"]]
            # Each table value is the mean over keyframes of the per-keyframe values beside it.
            for key in ("l1_rel", "delta1", "nll", "ece", "coverage50", "coverage90", "ause_l1_rel"):
                assert m[key] == pytest.approx(np.mean([x[key] for x in per]), rel=1e-5), (table, row, key)
            assert m["ause_l1_rel"] >= -1e-9  # the oracle is the best ranking
            for solve in per:
                assert isinstance(solve["converged"], bool) and solve["steps"] >= 0
                if "stop_reason" in solve:  # eval.run records fj.stop_reason where it has it
                    assert solve["converged"] == (solve["stop_reason"] == "converged")
    assert metrics["frames"] == 3 and metrics["keyframes"] >= 1
    assert metrics["failed_keyframes"] == 0
    assert set(metrics["stage_times_s"]) == {"network", "pose", "photometric", "warping", "extraction"}
    assert metrics["pose_refinement"].startswith("RotationRefinement(")
    assert metrics["stage_times_s"]["extraction"] > 0 and metrics["stage_times_s"]["network"] > 0
    assert metrics["prior"].startswith("network:")
    # Better than a uniform volume (log K nats) on the scene it fused: the network's and the fusion's GT NLL.
    assert metrics["fusion"]["fused"]["nll"] < np.log(64) and metrics["fusion"]["network"]["nll"] < np.log(64)
    assert metrics["regularisation"]["normals"] == metrics["fusion"]["fused"] == metrics["warping"]["on"]
    assert "pooled" in metrics
    assert "## Table 1: fusion" in (folder / "tables.md").read_text()
    pngs = sorted(folder.glob("*.png"))
    assert {p.name for p in pngs} >= {
        "pdfs.png",
        "depth_keyframe00.png",
        "reliability.png",
        "sparsification.png",
    }
    assert metrics["calibration"].startswith("fitted") or metrics["calibration"] == "paper"
    assert "## Table 4: probabilistic scores" in (folder / "tables.md").read_text()
    assert set(metrics["per_keyframe"][0]["rows"]["fusion/fused"]) >= {"nll", "coverage90", "ause_l1_rel"}
    for p in pngs:
        img = cv2.imread(str(p))
        assert img is not None and img.shape[0] > 200 and img.shape[1] > 400
        assert img.std() > 10  # not a blank canvas
    assert not list(out.glob(".*"))  # no temporaries left
    # The summary beside the folder is what the README's results are generated from (eval.readme).
    summary = json.loads((out / "tiny.json").read_text())
    assert summary == metrics and summary["command"].startswith("python -m eval --path ")
    assert summary["command"].endswith("--record") and "results_NaN" in summary["command"]
    assert "NaN" not in (out / "tiny.json").read_text().replace("results_NaN", "")  # null, not NaN
    assert missing_provenance(summary) == []
    assert summary["machine"]["cpu_count"] >= 1 and summary["num_bins"] == 64
    assert isinstance(summary["machine"]["cpu"], str) and summary["machine"]["cpu"]
    from eval.readme import render

    block = render(out)
    assert "### tiny" in block and "#### Table 1: fusion" in block and "#### Table 4" in block
    assert "- L1-rel: Fused" in block and "- NLL: Fused" in block


@pytest.mark.slow
def test_eval_cli_ctrl_c_leaves_results_unchanged(tiny_sequence, tmp_path):
    import signal
    import time

    out = tmp_path / "results"
    (out / "tiny").mkdir(parents=True)
    (out / "tiny" / "metrics.json").write_text("old\n")
    # The uniform prior: the interruption does not depend on it, and the network's compilation (during
    # which the interrupt waits) is the end-to-end test's.
    with sigint_for_children():
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "eval",
                "--path",
                str(tiny_sequence),
                "--out",
                str(out),
                "--prior",
                "uniform",
            ],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
    # Wait until the run is under way (the progress bar is on stderr), then interrupt it.
    seen = ""
    deadline = time.time() + 300
    while "frames" not in seen and time.time() < deadline:
        seen += proc.stderr.read(1)
    proc.send_signal(signal.SIGINT)
    _, rest = proc.communicate(timeout=120)
    assert proc.returncode == 130, (seen + rest)[-2000:]
    last = (seen + rest).strip().splitlines()[-1]
    assert last.endswith(f"error: interrupted; {out}/tiny unchanged"), last
    assert "Traceback" not in seen + rest
    assert (out / "tiny" / "metrics.json").read_text() == "old\n"
    assert not list(out.glob(".*"))


def _one_line_error(r, *needles):
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    lines = [line for line in r.stderr.strip().splitlines() if line]
    assert len(lines) == 1, r.stderr
    for n in needles:
        assert n in lines[0], lines[0]


@pytest.mark.parametrize(
    "args, needles",
    [
        (["--seq", "fr9/nothing"], ["unknown TUM sequence 'fr9/nothing'", "fr1/xyz"]),
        (["--frames", "0"], ["FRAMES must be a positive integer, got '0'"]),
        (["--frames", "x"], ["FRAMES must be a positive integer, got 'x'"]),
        (["--path", "/nonexistent/seq"], ["/nonexistent/seq"]),
        (["--checkpoint", "/nonexistent/ckpt.msgpack"], ["/nonexistent/ckpt.msgpack"]),
        (["--lambda-normal", "nan"], ["a weight must be finite and >= 0, got 'nan'"]),
        (["--lambda-normal", "-1"], ["a weight must be finite and >= 0, got '-1'"]),
        (["--time-offset", "x"], ["--time-offset must be a finite number of seconds, got 'x'"]),
        (["--time-offset", "inf"], ["--time-offset must be a finite number of seconds, got 'inf'"]),
    ],
)
def test_eval_cli_bad_input(args, needles, tmp_path, capsys, tiny_sequence):
    out = tmp_path / "results"
    if "--checkpoint" in args:  # read after the sequence: the small one, not the 40-frame default
        args = [*args, "--path", str(tiny_sequence)]
    with pytest.raises(SystemExit) as e:
        raise SystemExit(main([*args, "--out", str(out), "--no-progress", "--no-download"]))
    assert e.value.code == 2
    err = capsys.readouterr().err
    lines = [line for line in err.strip().splitlines() if line]
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], lines[0]
    assert not out.exists() or not any(out.iterdir())


def test_eval_cli_bad_files(tiny_sequence, tmp_path, capfd):
    import shutil

    # A depth PNG that is 8-bit, and then a truncated one: exit 2 naming the file, nothing in results/.
    for kind in ("8bit", "truncated"):
        seq = tmp_path / kind
        shutil.copytree(tiny_sequence, seq)
        depth = sorted((seq / "depth").glob("*.png"))[1]
        if kind == "8bit":
            cv2.imwrite(str(depth), np.zeros((480, 640), np.uint8))
        else:
            depth.write_bytes(depth.read_bytes()[:200])
        out = tmp_path / f"results_{kind}"
        assert main(["--path", str(seq), "--out", str(out), "--no-progress"]) == 2
        # capfd: file descriptor 2 itself, where libpng would print its own "libpng error" line.
        err = capfd.readouterr().err.strip().splitlines()
        assert len(err) == 1 and depth.name in err[0], err
        assert not out.exists()


def test_eval_cli_too_few_frames_says_why(tiny_sequence, tmp_path, capsys):
    import shutil

    seq = tmp_path / "nopose"
    shutil.copytree(tiny_sequence, seq)
    lines = (seq / "groundtruth.txt").read_text().splitlines()
    data = [line for line in lines if not line.startswith("#")]
    first_rgb = float(
        [x for x in (seq / "rgb.txt").read_text().splitlines() if not x.startswith("#")][0].split()[0]
    )
    # The ground truth now starts after the first RGB frame ... and ends before the second.
    keep = [line for line in data if first_rgb - 0.001 < float(line.split()[0]) < first_rgb + 0.02]
    (seq / "groundtruth.txt").write_text("\n".join(keep) + "\n")
    assert main(["--path", str(seq), "--out", str(tmp_path / "r"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "need at least 2 usable frames, got 1" in err[0], err
    assert "3 RGB frames dropped for lying outside the ground-truth time span" in err[0], err


def test_eval_cli_rgb_without_depth_and_missing_ground_truth(tiny_sequence, tmp_path, capsys):
    import shutil

    seq = tmp_path / "nodepth"
    shutil.copytree(tiny_sequence, seq)
    lines = (seq / "depth.txt").read_text().splitlines()
    data = [line for line in lines if not line.startswith("#")]
    (seq / "depth.txt").write_text(
        "\n".join([line for line in lines if line.startswith("#")] + data[:-1]) + "\n"
    )
    last_rgb = [line for line in (seq / "rgb.txt").read_text().splitlines() if not line.startswith("#")][-1]
    out = tmp_path / "results"
    assert main(["--path", str(seq), "--out", str(out), "--no-progress", "--strict"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and last_rgb.split()[1] in err[0] and "no depth frame within 0.02 s" in err[0], err
    assert not out.exists()
    (seq / "groundtruth.txt").unlink()
    assert main(["--path", str(seq), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "groundtruth.txt" in err[0], err


def test_throughput_bad_input_is_one_line_exit_2(tmp_path, capsys):
    from eval.throughput import main as throughput_main

    for argv, needle in [
        (["--seq", "fr9/nothing"], "--seq fr9/nothing: not one of fr1/"),
        (["--tum-root", str(tmp_path)], f"{tmp_path / 'rgbd_dataset_freiburg1_rpy'}: no such folder"),
    ]:
        assert throughput_main([*argv, "--out", str(tmp_path / "t.json")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "t.json").exists()


def test_evaluate_sequence_pairs_a_fitted_stopping_rule_only_with_its_own_lambda(tiny_sequence):
    """A prior source whose stopping rule was fitted with its lambda: evaluate_sequence without a lambda
    uses both (as `python -m eval` does); at another lambda the rule is not used, StencilNewton() is."""
    import fusion_jax as fj
    from eval.priors import PriorSource, solver_name
    from eval.run import evaluate_sequence, normal_term
    from fusion_jax.data import load_tum

    config = fj.FusionConfig(width=32, height=24)
    source = PriorSource(config)
    rule = fj.StencilNewton(max_steps=3, early_stop=True)
    source.lambda_normal, source.extraction_solver = 1e4, rule
    assert normal_term(source) == (1e4, rule)
    assert normal_term(source, 1e4) == (1e4, rule)
    assert normal_term(source, 1e7) == (1e7, fj.StencilNewton())
    assert normal_term(PriorSource(config)) == (fj.NormalRegulariser.paper_weight, fj.StencilNewton())
    # And evaluate_sequence runs with them (a 2-frame scene at 32x24).
    frames = load_tum(tiny_sequence, config=config, max_frames=2).frames
    result = evaluate_sequence(frames, source, config, pose_refinement=fj.NoPoseRefinement(), progress=False)
    assert (result.lambda_normal, result.extraction) == (1e4, solver_name(rule))
    assert source.extraction_solver == rule  # left as it was

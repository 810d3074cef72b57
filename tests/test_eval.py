"""The evaluation: metrics against hand-computed values, and the CLI end to end on files it reads."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from eval.cli import main
from eval.metrics import average_metrics, depth_metrics, error_sums, pooled_metrics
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


def run_cli(*args, cwd=ROOT):
    return subprocess.run(
        [sys.executable, "-m", "eval", *args], cwd=cwd, capture_output=True, text=True, timeout=900
    )


def test_eval_cli_end_to_end(tiny_sequence, tmp_path):
    out = tmp_path / "results"
    r = run_cli("--path", str(tiny_sequence), "--out", str(out), "--no-progress")
    assert r.returncode == 0, r.stderr[-2000:]
    folder = out / "tiny"
    assert f"results in {folder}/" in r.stdout
    metrics = json.loads((folder / "metrics.json").read_text())
    for table, rows in {
        "fusion": ("network", "photometric", "fused", "constant"),
        "regularisation": ("none", "smoothing", "tv", "normals"),
        "warping": ("off", "on"),
    }.items():
        for row in rows:
            m = metrics[table][row]
            assert set(m) == {"l1_rel", "l2_rel", "rmse", "delta1", "rmse_log"}
            assert 0 <= m["l1_rel"] < 5 and 0 <= m["delta1"] <= 1
    assert metrics["frames"] == 4 and metrics["keyframes"] >= 1
    assert metrics["prior"].startswith("network:")
    assert metrics["regularisation"]["normals"] == metrics["fusion"]["fused"] == metrics["warping"]["on"]
    assert "pooled" in metrics
    assert "## Table 1: fusion" in (folder / "tables.md").read_text()
    pngs = sorted(folder.glob("*.png"))
    assert {p.name for p in pngs} >= {"pdfs.png", "depth_keyframe00.png"}
    for p in pngs:
        img = cv2.imread(str(p))
        assert img is not None and img.shape[0] > 200 and img.shape[1] > 400
        assert img.std() > 10  # not a blank canvas
    assert not list(out.glob(".*"))  # no temporaries left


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
    ],
)
def test_eval_cli_bad_input(args, needles, tmp_path, capsys):
    out = tmp_path / "results"
    with pytest.raises(SystemExit) as e:
        raise SystemExit(main([*args, "--out", str(out), "--no-progress", "--no-download"]))
    assert e.value.code == 2
    err = capsys.readouterr().err
    lines = [line for line in err.strip().splitlines() if line]
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], lines[0]
    assert not out.exists() or not any(out.iterdir())


def test_eval_cli_bad_files(tiny_sequence, tmp_path, capsys):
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
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and depth.name in err[0], err
        assert not out.exists()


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
    assert main(["--path", str(seq), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and last_rgb.split()[1] in err[0] and "no depth frame within 0.02 s" in err[0], err
    assert not out.exists()
    (seq / "groundtruth.txt").unlink()
    assert main(["--path", str(seq), "--out", str(out), "--no-progress", "--drop-unmatched"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "groundtruth.txt" in err[0], err

"""Many sequences / scenes in one command (fusion_jax/cluster.py): `python -m eval --path A,B,C` one after
another and as tasks on a real local Ray cluster, `fusion-jax reconstruct A B C`; a failing
input is reported by name and the others' results stay."""

from __future__ import annotations

import json
import shutil
import socket
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_reconstruct import FORMATS, scene  # noqa: F401  (the rendered-plane scene fixture)

from eval.cli import main as eval_main
from fusion_jax.cli import main as fusion_main
from fusion_jax.data import write_synthetic_sequence

# What differs between two runs of the same sequence: how long, where, by which command.
RUN_RECORD = ("wall_time_s", "stage_times_s", "command", "machine")


@pytest.fixture(scope="module")
def sequences(tmp_path_factory):
    root = tmp_path_factory.mktemp("seqs")
    return [write_synthetic_sequence(root / f"tiny{seed}", seed=seed, num_frames=3) for seed in (11, 12)]


def _scores(folder: Path) -> dict:
    m = json.loads((folder / "metrics.json").read_text())
    return {k: v for k, v in m.items() if k not in RUN_RECORD}


def _error_lines(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("error: ")]


# ray.init starts the cluster's processes with fork + exec from this (JAX-threaded) process.
@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")
@pytest.mark.slow
def test_eval_sequences_on_ray_equal_the_sequential_run(sequences, tmp_path, capsys):
    ray = pytest.importorskip("ray", reason="the [cluster] extra (Ray) is not installed")
    a, b = sequences
    missing = tmp_path / "no_such_sequence"
    # No figures: matplotlib's seconds per sequence are the end-to-end eval test's to check.
    common = ["--prior", "uniform", "--resolution", "64x48", "--no-progress", "--no-figures"]
    paths = f"{a},{missing},{b}"

    # One after another in this process: the missing folder fails, the two others are evaluated.
    assert eval_main(["--path", paths, "--out", str(tmp_path / "seq"), *common]) == 2
    out, err = capsys.readouterr()
    assert f"error: {missing}: sequence folder {missing} does not exist" in _error_lines(err)
    assert f"error: 1 of 3 sequences failed: {missing}; the others' results are kept" in err

    # One CPU: the two tasks run one after the other in one worker process, which compiles the eval's
    # programs once (a 2-CPU cluster starts two workers that each compile all of them: 2-3x the time).
    ray.init(num_cpus=1, include_dashboard=False)
    try:
        assert ray.cluster_resources()["CPU"] == 1
        code = eval_main(["--path", paths, "--out", str(tmp_path / "ray"), *common, "--ray", "auto"])
        assert ray.is_initialized()  # the caller's cluster: left running for the caller
    finally:
        ray.shutdown()
    out, err = capsys.readouterr()
    assert code == 2, err[-3000:]
    assert _error_lines(err) == [
        f"error: {missing}: sequence folder {missing} does not exist",
        f"error: 1 of 3 sequences failed: {missing}; the others' results are kept",
    ]
    assert "as Ray tasks (auto)" in out and out.count("done: 1 keyframes from 3 frames") == 2

    for name in ("tiny11", "tiny12"):
        ours, theirs = _scores(tmp_path / "ray" / name), _scores(tmp_path / "seq" / name)
        assert ours == theirs and ours["keyframes"] >= 1
        assert (tmp_path / "ray" / name / "tables.md").is_file()
        assert not list((tmp_path / "ray" / name).glob("*.png"))  # --no-figures
    assert not (tmp_path / "ray" / missing.name).exists()
    assert sorted(p.name for p in (tmp_path / "ray").iterdir()) == ["combined.md", "tiny11", "tiny12"]

    # The combined table: one row per sequence, from their metrics.json, and the failure by name.
    for run in ("seq", "ray"):
        table = (tmp_path / run / "combined.md").read_text()
        rows = [line for line in table.splitlines() if line.startswith("| tiny")]
        assert [r.split(" | ")[0] for r in rows] == ["| tiny11", "| tiny12"]
        m = json.loads((tmp_path / run / "tiny12" / "metrics.json").read_text())
        assert f"| {m['fusion']['fused']['l1_rel']:.3f} |" in rows[1]
        assert "paper Fused L1-rel" in table and f"Failed: {missing} (sequence folder" in table


def test_eval_sequences_bad_lists(sequences, tmp_path, capsys):
    pytest.importorskip("ray", reason="the [cluster] extra (Ray) is not installed")
    a, b = sequences
    same = tmp_path / "other" / a.name
    shutil.copytree(a, same)
    with socket.socket() as s:  # a port that nothing listens on once closed
        s.bind(("127.0.0.1", 0))
        closed = f"127.0.0.1:{s.getsockname()[1]}"
    for argv, needle in [
        (["--path", f"{a},,{b}"], "an empty entry between commas"),
        (["--path", f"{a},{same}"], "sequences of the same name (tiny11) would share OUT/<name>"),
        (["--path", f"{a},{b}", "--ray", closed], f"--ray {closed}: no Ray cluster answers there"),
        (["--path", str(a), "--ray", "head"], "--ray head: expected auto, HOST:PORT or ray://HOST:PORT"),
    ]:
        assert eval_main([*argv, "--out", str(tmp_path / "r"), "--no-progress"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "r").exists()


def test_reconstruct_several_folders(scene, tmp_path, capsys):  # noqa: F811
    root, _, _ = scene
    # Two scenes, each with its images and, beside them, its trajectory and K.txt.
    folders = [tmp_path / "room_a" / "rgb", tmp_path / "room_b" / "images"]
    for folder in folders:
        shutil.copytree(root / "images", folder)
        for f in ("traj.txt", "K.txt"):
            shutil.copy(root / f, folder.parent / f)
    missing = tmp_path / "room_c" / "rgb"
    common = ["--prior", "uniform", "--resolution", "64x48", "--no-progress", "--no-mesh", "--no-viewer"]
    argv = ["reconstruct", str(folders[0]), str(missing), str(folders[1]), "--poses", "../traj.txt"]
    code = fusion_main([*argv, "--intrinsics", "../K.txt", "--out", str(tmp_path / "out"), *common])
    out, err = capsys.readouterr()
    assert code == 2, err
    assert _error_lines(err)[-1] == f"error: 1 of 3 scenes failed: {missing}; the others' results are kept"
    assert any(line.startswith(f"error: {missing}: ") for line in _error_lines(err))
    assert "reconstructed 2 of 3 scenes" in out
    # Each in OUT/<scene name>: the folder above a generically named image folder.
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["room_a", "room_b"]

    # Each scene's folder is what the single-folder command writes for it.
    args = FORMATS["tum"](root)
    assert fusion_main(["reconstruct", *args, "--out", str(tmp_path / "single"), *common]) == 0
    capsys.readouterr()
    single = json.loads((tmp_path / "single" / "summary.json").read_text())
    for folder in folders:
        scene = tmp_path / "out" / folder.parent.name
        got = json.loads((scene / "summary.json").read_text())
        assert got["keyframes"] == single["keyframes"] and got["points"] == single["points"] > 0
        assert got["images"] == str(folder) and got["poses"] == str(folder / "../traj.txt")
        for kf in single["keyframes"]:
            for kind in ("depth", "uncertainty"):
                np.testing.assert_array_equal(
                    np.load(scene / kind / f"{kf['stem']}.npy"),
                    np.load(tmp_path / "single" / kind / f"{kf['stem']}.npy"),
                )
            name = f"preview/{kf['stem']}.png"
            previews = [cv2.imread(str(d / name)) for d in (scene, tmp_path / "single")]
            assert previews[0] is not None and np.array_equal(*previews)

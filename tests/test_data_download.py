"""TUM sequence resolution and download over real HTTP on loopback (no mocks)."""

from __future__ import annotations

import http.server
import io
import socket
import tarfile
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

from fusion_jax.data import TUM_SEQUENCES, DataError, load_tum, resolve_tum_sequence
from fusion_jax.data._tum import matrix_to_quat

FOLDER = "rgbd_dataset_freiburg1_xyz"
ARCHIVE = f"/freiburg1/{FOLDER}.tgz"


def _png(img) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def build_tgz(extra_member: str | None = None) -> bytes:
    """A two-frame fr1 sequence in TUM layout (640x480), packed as the TUM archives are."""
    files = {}
    rgb_lines, depth_lines, gt_lines = ["# color images"], ["# depth maps"], ["# ground truth trajectory"]
    for i, t in enumerate((1.0, 1.1)):
        img = np.full((480, 640, 3), 60 + 40 * i, np.uint8)
        files[f"rgb/{t:.6f}.png"] = _png(img)
        files[f"depth/{t + 0.005:.6f}.png"] = _png(np.full((480, 640), 10000, np.uint16))
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + 0.005:.6f} depth/{t + 0.005:.6f}.png")
    for t in (0.9, 1.2):
        q = matrix_to_quat(np.eye(3))
        gt_lines.append(f"{t} {t} 0 0 " + " ".join(map(str, q)))
    files["rgb.txt"] = ("\n".join(rgb_lines) + "\n").encode()
    files["depth.txt"] = ("\n".join(depth_lines) + "\n").encode()
    files["groundtruth.txt"] = ("\n".join(gt_lines) + "\n").encode()
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for name, data in files.items():
            info = tarfile.TarInfo(f"{FOLDER}/{name}")
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
        if extra_member is not None:
            info = tarfile.TarInfo(extra_member)
            info.size = 4
            tar.addfile(info, io.BytesIO(b"evil"))
    return buf.getvalue()


class Handler(http.server.BaseHTTPRequestHandler):
    archives: dict[str, bytes] = {}

    def log_message(self, *args):  # keep test output quiet
        pass

    def do_GET(self):
        if self.path.startswith("/truncated/"):
            body = self.archives["good"]
            self.send_response(200)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body[: len(body) // 3])  # then close: an interrupted transfer
            self.wfile.flush()
            self.close_connection = True
            return
        key = "evil" if self.path.startswith("/evil/") else "good"
        if not self.path.endswith(ARCHIVE):
            self.send_error(404)
            return
        body = self.archives[key]
        self.send_response(200)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)


@pytest.fixture(scope="module")
def server():
    Handler.archives = {"good": build_tgz(), "evil": build_tgz(extra_member=f"{FOLDER}/../../escaped.txt")}
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}"
    httpd.shutdown()
    httpd.server_close()


def closed_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens here now: connections are refused
    return port


def test_known_sequences():
    for name in ("360", "desk", "desk2", "floor", "plant", "room", "rpy", "teddy", "xyz"):
        assert f"fr1/{name}" in TUM_SEQUENCES
    seq = TUM_SEQUENCES["fr1/xyz"]
    assert seq.folder == FOLDER
    assert seq.url == "https://cvg.cit.tum.de/rgbd/dataset/freiburg1/rgbd_dataset_freiburg1_xyz.tgz"
    assert TUM_SEQUENCES["fr3/long_office_household"].url.endswith(
        "/freiburg3/rgbd_dataset_freiburg3_long_office_household.tgz"
    )
    for name in ("fr2/xyz", "fr2/rpy", "fr2/desk", "fr2/360_kidnap", "fr2/pioneer_360", "fr3/sitting_xyz"):
        assert name in TUM_SEQUENCES


def test_unknown_name_lists_known(tmp_path):
    with pytest.raises(DataError, match=r"fr9/nope.*fr1/xyz"):
        resolve_tum_sequence("fr9/nope", tmp_path)


def test_existing_folder_needs_no_network(tmp_path):
    (tmp_path / FOLDER).mkdir()
    port = closed_port()
    got = resolve_tum_sequence("fr1/xyz", tmp_path, base_url=f"http://127.0.0.1:{port}", progress=False)
    assert got == tmp_path / FOLDER


def test_download_extract_and_load(tmp_path, server):
    root = tmp_path / "tum"
    got = resolve_tum_sequence("fr1/xyz", root, base_url=server, progress=False)
    assert got == root / FOLDER and (got / "rgb.txt").is_file()
    assert sorted(p.name for p in root.iterdir()) == [FOLDER]  # no temporaries left
    seq = load_tum(got, max_frames=2)
    assert len(seq) == 2 and float(seq.frames[0].intrinsics.fx) == pytest.approx(517.306408 * 0.4, rel=1e-6)
    assert resolve_tum_sequence("fr1/xyz", root, base_url=server, progress=False) == got


def test_interrupted_transfer_leaves_nothing(tmp_path, server):
    root = tmp_path / "tum"
    with pytest.raises(DataError, match=r"interrupted.*rgbd_dataset_freiburg1_xyz\.tgz"):
        resolve_tum_sequence("fr1/xyz", root, base_url=server + "/truncated", progress=False)
    assert list(root.iterdir()) == []


def test_refused_connection_gives_offline_message(tmp_path):
    root = tmp_path / "tum"
    url = f"http://127.0.0.1:{closed_port()}"
    with pytest.raises(DataError) as err:
        resolve_tum_sequence("fr1/xyz", root, base_url=url, progress=False)
    msg = str(err.value)
    assert "\n" not in msg and "offline" in msg
    assert f"{url}/freiburg1/{FOLDER}.tgz" in msg and str(root / FOLDER) in msg
    assert list(root.iterdir()) == []


def test_http_error_and_download_disabled(tmp_path, server):
    root = tmp_path / "tum"
    with pytest.raises(DataError, match="404"):
        resolve_tum_sequence("fr1/desk", root, base_url=server + "/missing", progress=False)
    assert list(root.iterdir()) == []
    with pytest.raises(DataError, match=r"not found.*rgbd_dataset_freiburg1_xyz\.tgz"):
        resolve_tum_sequence("fr1/xyz", root, download=False)


def test_archive_escaping_target_is_refused(tmp_path, server):
    root = tmp_path / "a" / "tum"
    with pytest.raises(DataError, match="outside"):
        resolve_tum_sequence("fr1/xyz", root, base_url=server + "/evil", progress=False)
    assert list(root.iterdir()) == []
    assert not list(Path(tmp_path).rglob("escaped.txt"))

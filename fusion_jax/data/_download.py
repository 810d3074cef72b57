"""Known TUM RGB-D sequences and an atomic, resumable-by-retry download of one into a local root."""

from __future__ import annotations

import http.client
import os
import shutil
import tarfile
import tempfile
import urllib.error
import urllib.request
from pathlib import Path
from typing import NamedTuple

from tqdm import tqdm

from ._frame import DataError

TUM_BASE_URL = "https://cvg.cit.tum.de/rgbd/dataset"


class TumSequence(NamedTuple):
    """A TUM RGB-D sequence: its folder name (also the archive's top folder) and its archive URL."""

    folder: str
    url: str


def _seq(fr: int, name: str) -> TumSequence:
    folder = f"rgbd_dataset_freiburg{fr}_{name}"
    return TumSequence(folder, f"{TUM_BASE_URL}/freiburg{fr}/{folder}.tgz")


_NAMES = {
    # The nine fr1 sequences of the paper's tables.
    1: ["360", "desk", "desk2", "floor", "plant", "room", "rpy", "teddy", "xyz"],
    2: [
        "xyz", "rpy", "desk", "desk_with_person", "360_hemisphere", "360_kidnap", "large_no_loop",
        "large_with_loop", "pioneer_360", "pioneer_slam", "pioneer_slam2", "pioneer_slam3",
        "coke", "dishes", "flowerbouquet", "flowerbouquet_brownbackground",
        "metallic_sphere", "metallic_sphere2",
    ],
    3: [
        "long_office_household", "nostructure_notexture_far", "nostructure_notexture_near_withloop",
        "nostructure_texture_far", "nostructure_texture_near_withloop", "structure_notexture_far",
        "structure_notexture_near", "structure_texture_far", "structure_texture_near",
        "sitting_static", "sitting_xyz", "sitting_halfsphere", "sitting_rpy",
        "walking_static", "walking_xyz", "walking_halfsphere", "walking_rpy",
        "cabinet", "large_cabinet", "teddy",
    ],
}  # fmt: skip

TUM_SEQUENCES: dict[str, TumSequence] = {
    f"fr{fr}/{n}": _seq(fr, n) for fr, names in _NAMES.items() for n in names
}

_CHUNK = 1 << 20


def _url(seq: TumSequence, base_url: str | None) -> str:
    if base_url is None:
        return seq.url
    return base_url.rstrip("/") + seq.url[len(TUM_BASE_URL) :]


def _download(url: str, dest: Path, progress: bool) -> None:
    """Stream url into dest; a short body (fewer bytes than Content-Length) is an error."""
    with urllib.request.urlopen(url, timeout=60) as resp, open(dest, "wb") as out:
        length = resp.headers.get("Content-Length")
        total = int(length) if length is not None and length.isdigit() else None
        got = 0
        with tqdm(total=total, unit="B", unit_scale=True, desc=Path(url).name, disable=not progress) as bar:
            while True:
                try:
                    chunk = resp.read(_CHUNK)
                except http.client.IncompleteRead as e:
                    got += len(e.partial)
                    chunk = b""
                if not chunk:
                    break
                out.write(chunk)
                got += len(chunk)
                bar.update(len(chunk))
        if total is not None and got < total:
            raise DataError(f"interrupted download of {url}: got {got} of {total} bytes; run again to retry")


def _safe_extract(archive: Path, target: Path) -> None:
    """Extract a .tgz into target, refusing members (or links) that would land outside it."""
    root = target.resolve()
    try:
        with tarfile.open(archive, "r:*") as tar:
            members = tar.getmembers()
            for m in members:
                dest = (root / m.name).resolve()
                if dest != root and root not in dest.parents:
                    raise DataError(
                        f"refusing archive member outside the target folder: {m.name!r} in {archive}"
                    )
                if m.issym() or m.islnk():
                    link = (
                        (dest.parent / m.linkname).resolve() if m.issym() else (root / m.linkname).resolve()
                    )
                    if link != root and root not in link.parents:
                        raise DataError(
                            f"refusing archive link pointing outside the target: {m.name!r} in {archive}"
                        )
                if not (m.isfile() or m.isdir() or m.issym() or m.islnk()):
                    raise DataError(f"refusing special archive member {m.name!r} in {archive}")
            # The "data" filter (Python >= 3.11.4) re-checks the same and drops odd permissions.
            kwargs = {"filter": "data"} if hasattr(tarfile, "data_filter") else {}
            tar.extractall(root, members=members, **kwargs)
    except (tarfile.TarError, EOFError, OSError) as e:
        raise DataError(f"corrupt or truncated archive {archive}: {e}") from None


def resolve_tum_sequence(
    seq: str,
    tum_root: str | Path,
    *,
    download: bool = True,
    base_url: str | None = None,
    progress: bool = True,
) -> Path:
    """The folder of TUM sequence ``seq`` (e.g. "fr1/xyz") under ``tum_root``, downloading it if absent.

    Atomic: the archive goes to a temporary file in ``tum_root`` and is extracted into a temporary folder
    there, and only the finished sequence folder is renamed into place; on any failure (also Ctrl-C) the
    temporaries are removed, so a retry starts clean. Offline: DataError naming the URL and where to put it.
    """
    if seq not in TUM_SEQUENCES:
        raise DataError(f"unknown TUM sequence {seq!r}; known: {', '.join(TUM_SEQUENCES)}")
    info = TUM_SEQUENCES[seq]
    root = Path(tum_root)
    folder = root / info.folder
    if folder.is_dir():
        return folder
    url = _url(info, base_url)
    manual = f"download {url} and extract it so that {folder / 'rgb.txt'} exists"
    if not download:
        raise DataError(f"TUM sequence {seq} not found at {folder}; {manual}")
    root.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{info.folder}.", suffix=".tgz.part", dir=root)
    os.close(fd)
    tmp_file = Path(tmp_name)
    tmp_dir = Path(tempfile.mkdtemp(prefix=f".{info.folder}.extract-", dir=root))
    try:
        try:
            _download(url, tmp_file, progress)
        except urllib.error.HTTPError as e:
            raise DataError(f"cannot download {url}: HTTP {e.code} {e.reason}; {manual}") from None
        except urllib.error.URLError as e:  # refused, DNS failure, no route: the machine is offline
            raise DataError(f"cannot reach {url} (offline? {e.reason}); {manual}") from None
        except (http.client.HTTPException, OSError) as e:  # reset or timed out mid-transfer
            raise DataError(f"interrupted download of {url}: {e!r}; run again to retry") from None
        _safe_extract(tmp_file, tmp_dir)
        extracted = tmp_dir / info.folder
        if not extracted.is_dir():
            raise DataError(f"archive {url} has no top folder {info.folder}/")
        try:
            os.rename(extracted, folder)
        except OSError:
            if not folder.is_dir():  # another process may have finished the same sequence first
                raise
    finally:
        tmp_file.unlink(missing_ok=True)
        shutil.rmtree(tmp_dir, ignore_errors=True)
    return folder

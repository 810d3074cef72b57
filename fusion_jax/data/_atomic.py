"""``atomic_dir`` / ``atomic_file``: write a folder (a file) into a temporary sibling, then rename it.

The one temp-then-rename of the project (evaluation results, synthetic sequences, downloads,
reconstructions; checkpoints, caches and summaries with ``atomic_file``). A reader never sees a
half-written folder: on success the finished folder replaces any old one in one rename; on failure (an
exception, Ctrl-C) the temporary folder is removed. A process killed outright (SIGKILL) cannot clean
up, so its temporary folder carries its pid in its name (``.<name>.tmp-<pid>-<random>``) and the next
``atomic_dir`` for the same parent removes the temporary folders of processes that no longer exist.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

_TMP = re.compile(r"^\.(?P<name>.+)\.(?:tmp|old)-(?P<pid>\d+)-[A-Za-z0-9_]+$")


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def remove_stale_temporaries(parent: Path) -> list[Path]:
    """Remove ``.<name>.tmp-<pid>-*`` / ``.old-`` folders in ``parent`` whose process is gone; return them."""
    removed = []
    if not parent.is_dir():
        return removed
    for child in parent.iterdir():
        m = _TMP.match(child.name)
        if m and child.is_dir() and not _pid_alive(int(m["pid"])):
            shutil.rmtree(child, ignore_errors=True)
            removed.append(child)
    return removed


def _temporary(parent: Path, name: str, kind: str) -> Path:
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.{kind}-{os.getpid()}-", dir=parent))
    # mkdtemp makes the folder 0700; a results folder is for everyone to read (0755 before the umask).
    umask = os.umask(0)
    os.umask(umask)
    tmp.chmod((0o755 & ~umask) | 0o700)
    return tmp


@contextlib.contextmanager
def atomic_dir(out_dir: str | Path) -> Iterator[Path]:
    """Yield an empty temporary folder beside ``out_dir``; on a clean exit it becomes ``out_dir``.

    An existing ``out_dir`` is replaced as a whole (moved aside, then deleted) only after the new
    contents are complete. Parents are created as needed.
    """
    out = Path(out_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(out.parent)
    tmp = _temporary(out.parent, out.name, "tmp")
    try:
        yield tmp
        if out.exists():
            old = _temporary(out.parent, out.name, "old")
            os.rename(out, old / "x")
            shutil.rmtree(old, ignore_errors=True)
        os.rename(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@contextlib.contextmanager
def atomic_file(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix, so writers that go by it still work); on a
    clean exit it is renamed onto ``path`` in one step, on failure removed. Parents are created."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{out.stem}.tmp-{os.getpid()}-", suffix=out.suffix, dir=out.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        tmp.chmod(0o644 & ~_umask())
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)


def _umask() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return umask

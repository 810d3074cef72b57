"""Where a recorded result came from: the command, the machine, the code (commit, dirty tree) and the
versions of the numerical libraries. Every writer of ``results/*.json`` puts ``provenance(command)`` in
its record, and ``eval.readme`` refuses a record without it (``missing_provenance``).
"""

from __future__ import annotations

import importlib.metadata
import os
import platform
import re
import shlex
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# The libraries whose versions decide the numbers (the solver's results move with optimistix/lineax).
VERSIONED = ("jax", "jaxlib", "equinox", "optimistix", "lineax", "numpy")
# The fields a record must carry, each checked by ``missing_provenance``.
FIELDS = ("command", "machine", "commit", "dirty", "versions")
REQUIRED_VERSIONS = ("jax", "equinox", "optimistix", "lineax")


def cpu_model() -> str:
    """The CPU's model name (Linux's /proc/cpuinfo, else ``platform.processor()``): two 2-core machines
    of this project differed 1.8x in speed, so a time is only comparable with its CPU named."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_record() -> dict[str, str | int]:
    """The machine a result was measured on (recorded next to every number the README shows)."""
    import jax

    d = jax.devices()[0]
    return {
        "device": f"{d.platform}:{d.device_kind}",
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count() or 0,
        "machine": platform.machine(),
        "jax": jax.__version__,
    }


def _git(*args: str) -> str | None:
    try:
        r = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout if r.returncode == 0 else None


def code_record() -> dict:
    """The commit of this checkout and whether its tree differs from it. ``dirty_files``: the changed
    paths, ``results/`` left out (a run that records several results dirties it by its own writes).
    Outside a git checkout (an installed copy) commit and dirty are None: such a record is not one the
    README accepts."""
    head = _git("rev-parse", "HEAD")
    status = _git("status", "--porcelain", "--", ".", ":(exclude)results") if head else None
    changed = [line[3:] for line in status.splitlines()] if status is not None else None
    return {
        "commit": head.strip() if head else None,
        "dirty": bool(changed) if changed is not None else None,
        "dirty_files": changed[:20] if changed else [],
        "versions": {name: _version(name) for name in VERSIONED},
    }


def _version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def command_line(module: str, argv: list[str] | None) -> str:
    """The command as a user types it: ``python -m MODULE`` and its arguments (``argv``; None: the
    process's own)."""
    return shlex.join(["python", "-m", module, *(sys.argv[1:] if argv is None else argv)])


def provenance(command: str) -> dict:
    """The fields every ``results/*.json`` carries: command, machine, commit, dirty, versions."""
    return {"command": command, "machine": machine_record(), **code_record()}


def missing_provenance(record: dict) -> list[str]:
    """The provenance fields ``record`` lacks or holds in a form no writer produces (empty: complete)."""
    missing = []
    if not isinstance(record.get("command"), str) or not record["command"]:
        missing.append("command")
    machine = record.get("machine")
    if not isinstance(machine, dict) or not machine.get("cpu"):
        missing.append("machine (with its cpu)")
    if not isinstance(record.get("commit"), str) or not re.fullmatch(r"[0-9a-f]{40}", record["commit"]):
        missing.append("commit")
    if not isinstance(record.get("dirty"), bool):
        missing.append("dirty")
    versions = record.get("versions")
    absent = [v for v in REQUIRED_VERSIONS if not isinstance(versions, dict) or not versions.get(v)]
    if absent:
        missing.append("versions of " + ", ".join(absent))
    return missing


def provenance_text(record: dict) -> str:
    """One line for the README: the command, machine, commit and library versions of a record."""
    m = record["machine"]
    v = record["versions"]
    where = f"{m.get('device')}, {m['cpu']}, {m.get('cpu_count')} cores, {m.get('machine')}"
    tree = " with uncommitted changes" if record["dirty"] else ""
    libs = ", ".join(f"{k} {v[k]}" for k in REQUIRED_VERSIONS)
    return f"Command: `{record['command']}`; machine: {where}; commit {record['commit'][:10]}{tree}; {libs}."

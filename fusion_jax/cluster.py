"""Many scenes or sequences in one command: each a task, one after another here or as Ray tasks.

The one runner of the CLIs' multi-input commands (``fusion-jax reconstruct A B C``, ``python -m eval
--seq fr1/xyz,fr1/desk``). A task is a module-level function that does one input's whole job as the
single-input command does (its own output folder, written atomically) and returns ``(exit code,
value)``; ``run_tasks`` runs the tasks in this process (``ray=None``), or with ``ray="auto"`` (the Ray
cluster this machine runs or is told of by RAY_ADDRESS, else a new local one) or ``ray=ADDRESS`` (a
cluster's head, ``HOST:6379`` or ``ray://HOST:10001``) one Ray task each. Whatever way, a task that fails
(an exit code, an exception, a lost worker) is reported by its name and the others carry on.

Ray is the optional extra ``pip install -e .[cluster]``; every node of a cluster needs this package
installed (the tasks import it) and, to find all results in one place, the same output folder (a
shared filesystem); the value each task returns comes back to the driver either way.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import socket
import sys
import traceback
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any


class ClusterError(RuntimeError):
    """Ray is missing or its cluster cannot be reached (the CLIs: one line, exit 2)."""


@dataclasses.dataclass(frozen=True)
class Task:
    """``fn(*args)`` -> (exit code, value), reported as ``name``."""

    name: str
    fn: Callable[..., tuple[int, Any]]
    args: tuple = ()


@dataclasses.dataclass
class Outcome:
    name: str
    code: int  # the task's exit code; 1 for an exception or a lost worker, 130 interrupted / not run
    value: Any = None
    stdout: str = ""
    stderr: str = ""

    @property
    def ok(self) -> bool:
        return self.code == 0

    @property
    def error(self) -> str:
        """One line saying why it failed: its last ``error:`` line, else its last line of stderr."""
        lines = [line.strip() for line in self.stderr.splitlines() if line.strip()]
        for line in reversed(lines):
            if line.startswith("error:"):
                return line[len("error:") :].strip()
        return lines[-1] if lines else f"exit code {self.code}"


class _Tee(io.TextIOBase):
    """Writes through to ``stream`` and keeps a copy (a sequential task's stderr stays live)."""

    def __init__(self, stream):
        self.stream, self.copy = stream, io.StringIO()

    def write(self, text):
        self.copy.write(text)
        return self.stream.write(text)

    def flush(self):
        self.stream.flush()

    def isatty(self):
        return self.stream.isatty()


def _call(fn, args, capture: bool) -> dict:
    """Run one task; ``capture``: its stdout and stderr are returned, not printed (a Ray worker's)."""
    out = io.StringIO() if capture else sys.stdout
    err = io.StringIO() if capture else _Tee(sys.stderr)
    code, value = 1, None
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code, value = fn(*args)
        except Exception:  # a bug, not bad input: its traceback goes with the report
            traceback.print_exc()
    text = err.getvalue() if capture else err.copy.getvalue()
    return {
        "code": int(code),
        "value": value,
        "stdout": out.getvalue() if capture else "",
        "stderr": text,
    }


def connect(address: str):
    """Connect to the Ray cluster (``auto``: this machine's or RAY_ADDRESS's, else a new local one).
    Returns the ``ray`` module and whether this call started the connection (then ``ray.shutdown()``)."""
    try:
        import ray
    except ImportError:
        raise ClusterError("--ray needs Ray: pip install -e '.[cluster]' (or pip install ray)") from None
    if ray.is_initialized():  # a caller (a test, a notebook) already connected
        return ray, False
    _reachable(address)
    try:
        ray.init(
            address=None if address == "auto" else address,
            include_dashboard=False,
            log_to_driver=False,  # the tasks' output comes back with their results
            configure_logging=False,
        )
    except (ConnectionError, RuntimeError, ValueError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ClusterError(f"--ray {address}: cannot connect to the Ray cluster: {first}") from None
    return ray, True


def _reachable(address: str) -> None:
    """A HOST:PORT (a head's GCS, ``ray://HOST:PORT`` a Ray client server) that accepts no connection is
    an error at once: ``ray.init`` would retry it for minutes."""
    if address == "auto":
        return
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not (host and port.isdigit()):
        raise ClusterError(f"--ray {address}: expected auto, HOST:PORT or ray://HOST:PORT")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=10).close()
    except OSError as e:
        raise ClusterError(f"--ray {address}: no Ray cluster answers there ({e.strerror or e})") from None


def run_tasks(
    tasks: Iterable[Task], ray: str | None = None, on_done: Callable[[Outcome], None] | None = None
) -> list[Outcome]:
    """Every task's outcome, in the tasks' order; ``on_done`` is called as each finishes. Ctrl-C stops
    the run: the tasks not finished then get code 130 (Ray tasks are cancelled)."""
    tasks = list(tasks)
    done = on_done or (lambda outcome: None)
    if ray is None:
        return _sequential(tasks, done)
    return _on_ray(tasks, ray, done)


def _sequential(tasks: list[Task], done) -> list[Outcome]:
    outcomes = []
    for i, task in enumerate(tasks):
        outcome = Outcome(task.name, **_call(task.fn, task.args, capture=False))
        outcomes.append(outcome)
        done(outcome)
        if outcome.code == 130:  # interrupted: the single-input command's own Ctrl-C handling ran
            outcomes += [Outcome(t.name, 130, stderr="error: not run (interrupted)") for t in tasks[i + 1 :]]
            break
    return outcomes


def _on_ray(tasks: list[Task], address: str, done) -> list[Outcome]:
    ray, started = connect(address)
    try:
        # One CPU each: a task's XLA programs use about one core (eval/run.py's note), so a cluster of N
        # cores runs N tasks at a time.
        remote = ray.remote(num_cpus=1, max_retries=0)(_call)
        refs = {remote.remote(t.fn, t.args, True): i for i, t in enumerate(tasks)}
        outcomes: list[Outcome | None] = [None] * len(tasks)
        pending = list(refs)
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                i = refs[ready[0]]
                try:
                    outcome = Outcome(tasks[i].name, **ray.get(ready[0]))
                except ray.exceptions.RayError as e:  # the worker died, the task could not run, ...
                    lines = str(e).strip().splitlines() or [type(e).__name__]
                    outcome = Outcome(tasks[i].name, 1, stderr=f"error: {type(e).__name__}: {lines[-1]}")
                outcomes[i] = outcome
                done(outcome)
        except KeyboardInterrupt:
            for ref in pending:
                ray.cancel(ref, force=True)
            for i, t in enumerate(tasks):
                if outcomes[i] is None:
                    outcomes[i] = Outcome(t.name, 130, stderr="error: not run (interrupted)")
        return outcomes
    finally:
        if started:
            ray.shutdown()


def exit_code(outcomes: list[Outcome]) -> int:
    """0 when every task succeeded; 130 when interrupted; 2 when every failure was bad input; else 1."""
    codes = {o.code for o in outcomes if not o.ok}
    if not codes:
        return 0
    if 130 in codes:
        return 130
    return 2 if codes == {2} else 1


def report_failures(outcomes: list[Outcome], what: str) -> None:
    """One ``error:`` line per failed task, naming it, and a count (stderr)."""
    failed = [o for o in outcomes if not o.ok]
    for o in failed:
        print(f"error: {o.name}: {o.error}", file=sys.stderr)
    if failed:
        print(
            f"error: {len(failed)} of {len(outcomes)} {what} failed: {', '.join(o.name for o in failed)}; "
            "the others' results are kept",
            file=sys.stderr,
        )


def echo(outcome: Outcome) -> None:
    """A Ray task's captured output, printed by the driver as the task finishes (a sequential task's
    was printed as it ran)."""
    if outcome.stdout:
        sys.stdout.write(outcome.stdout)
        sys.stdout.flush()
    if outcome.ok and outcome.stderr:
        sys.stderr.write(outcome.stderr)


# ``fusion-jax reconstruct A B C``: one task per folder, each the single-folder command.


def _reconstruct_task(namespace: dict) -> tuple[int, Any]:
    import argparse
    import json

    from .cli import out_dir, reconstruct_one
    from .data._xla_cache import enable_persistent_cache

    enable_persistent_cache()  # in a Ray worker as in the command (where this repeats its own call)
    args = argparse.Namespace(**namespace)
    code = reconstruct_one(args)
    summary = out_dir(args) / "summary.json"
    return code, json.loads(summary.read_text()) if code == 0 else None


def reconstruct_folders(args) -> int:
    """``fusion-jax reconstruct`` over ``args.images`` (a list of folders or videos): OUT/<scene name> each
    (``cli.scene_name``; the default OUT: results/reconstruction), sequentially or as Ray tasks
    (``args.ray``). The options are
    every scene's; a relative ``--poses`` / ``--intrinsics`` is taken from each IMAGES folder (a file in it,
    or beside it as ``../traj.txt``)."""
    from .cli import scene_name

    folders = [Path(f) for f in args.images]
    names = [scene_name(f) for f in folders]
    clash = sorted({n for n in names if names.count(n) > 1})
    if clash:
        same = ", ".join(clash)
        print(f"error: IMAGES of the same scene name ({same}) would share OUT/<name>", file=sys.stderr)
        return 2
    tasks = []
    for folder, name in zip(folders, names, strict=True):
        one = dict(vars(args), images=str(folder), out=str(Path(args.out) / name) if args.out else None)
        for key in ("poses", "intrinsics"):  # each scene its own files: a relative name is in its folder
            if one[key] is not None and not Path(one[key]).is_absolute():
                one[key] = str(folder / one[key])
        if args.ray is not None:
            one["no_progress"] = True  # a bar in a captured stream is noise
        tasks.append(Task(str(folder), _reconstruct_task, (one,)))
    try:
        outcomes = run_tasks(tasks, args.ray, on_done=echo if args.ray is not None else None)
    except ClusterError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    report_failures(outcomes, "scenes")
    ok = sum(o.ok for o in outcomes)
    print(f"reconstructed {ok} of {len(outcomes)} scenes" + (f" on Ray ({args.ray})" if args.ray else ""))
    return exit_code(outcomes)

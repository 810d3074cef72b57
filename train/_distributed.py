"""``python -m train`` across processes and hosts: ``jax.distributed`` from flags or the environment.

Every process runs the same command with its own ``--process-id`` (or ``JAX_PROCESS_ID``); process 0's
host runs the coordinator at ``--coordinator-address`` (``JAX_COORDINATOR_ADDRESS``), which every
process must reach; ``--num-processes`` (``JAX_NUM_PROCESSES``) of them take part. A flag wins over its
variable. On CPU the processes' collectives go over TCP (gloo).
"""

from __future__ import annotations

import argparse
import dataclasses
import os

# Flag (argparse dest) -> environment variable read when the flag is not given.
ENV = {
    "coordinator_address": "JAX_COORDINATOR_ADDRESS",
    "num_processes": "JAX_NUM_PROCESSES",
    "process_id": "JAX_PROCESS_ID",
}


@dataclasses.dataclass(frozen=True)
class Cluster:
    coordinator_address: str
    num_processes: int
    process_id: int


def add_arguments(ap: argparse.ArgumentParser) -> None:
    g = ap.add_argument_group("training across processes and hosts (jax.distributed)")
    g.add_argument(
        "--coordinator-address",
        default=None,
        metavar="HOST:PORT",
        help="process 0's host and a free port, the same for every process "
        "(default: $JAX_COORDINATOR_ADDRESS)",
    )
    g.add_argument(
        "--num-processes", default=None, metavar="N", help="processes (default: $JAX_NUM_PROCESSES)"
    )
    g.add_argument(
        "--process-id", default=None, metavar="I", help="this process, 0 .. N-1 (default: $JAX_PROCESS_ID)"
    )


def resolve(args: argparse.Namespace) -> Cluster | None:
    """The run's cluster from the flags or the environment; None for a single process. ValueError (one
    line naming the flag or variable) for an incomplete or inconsistent set."""
    given: dict[str, str] = {}
    source: dict[str, str] = {}
    for dest, var in ENV.items():
        flag = "--" + dest.replace("_", "-")
        value = getattr(args, dest)
        if value is None and os.environ.get(var):
            value, source[dest] = os.environ[var], var
        elif value is not None:
            source[dest] = flag
        if value is not None:
            given[dest] = value
    if not given:
        return None
    numbers = {}
    for dest in ("num_processes", "process_id"):
        if dest in given:
            try:
                numbers[dest] = int(given[dest])
            except ValueError:
                raise ValueError(f"{source[dest]} must be an integer, got {given[dest]!r}") from None
    n = numbers.get("num_processes")
    if n is not None and n < 1:
        raise ValueError(f"{source['num_processes']} must be >= 1, got {n}")
    if n == 1 and numbers.get("process_id", 0) == 0:
        return None  # one process: nothing to coordinate
    missing = [f"--{d.replace('_', '-')} (or {ENV[d]})" for d in ENV if d not in given]
    if missing:
        raise ValueError(f"a distributed run needs {' and '.join(missing)} as well")
    i = numbers["process_id"]
    if not 0 <= i < n:
        raise ValueError(f"{source['process_id']} must be in 0 .. {n - 1} for {n} processes, got {i}")
    address = given["coordinator_address"]
    host, sep, port = address.rpartition(":")
    if not (host and sep and port.isdigit() and 0 < int(port) < 65536):
        raise ValueError(f"{source['coordinator_address']} must be HOST:PORT, got {address!r}")
    return Cluster(address, n, i)


def initialize(cluster: Cluster) -> None:
    """Join the run (before any other JAX call). Blocks until every process has joined."""
    import jax

    # Gloo is jax 0.10's default for CPU collectives; older releases had none (cross-process programs
    # on CPU then fail), so ask for it unless the user chose one.
    if not os.environ.get("JAX_CPU_COLLECTIVES_IMPLEMENTATION"):
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=cluster.coordinator_address,
        num_processes=cluster.num_processes,
        process_id=cluster.process_id,
        # Everything is given: no guessing from SLURM / MPI variables that may describe another job.
        cluster_detection_method="deactivate",
    )


def sync(name: str) -> None:
    """Wait until every process reaches this point (a no-op on one process)."""
    import jax

    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)

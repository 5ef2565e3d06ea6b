"""One study across processes and hosts: JAX's multi-controller runtime for the scripts.

``--coordinator HOST:PORT --num-processes N --process-id I`` (all three, or none) start process
``I`` of ``N``; with none of them, a cluster environment that JAX detects (SLURM, Open MPI,
Kubernetes) is joined automatically (``jax.distributed.initialize()``), and without one the
script is a single process exactly as before. Every id is checked before JAX starts; a process
other than 0 first waits (at most ``--init-timeout`` s) for the coordinator's port to accept a
connection, so an unreachable coordinator is a clear error, never a hang. A process that dies
later is noticed by the others within ``--heartbeat-timeout`` s, and they stop too. On CPU the
collectives are gloo's.

Barriers and the short messages between the processes (a status, a count) go through the
distributed runtime's client (its barrier and key-value store, which take timeouts); numbers
that enter a computation are gathered with ``multihost_utils.process_allgather``.
"""

from __future__ import annotations

import socket
import time
from dataclasses import dataclass

from twipjax.optimize.multiprocess import check_processes, parse_coordinator

WAIT_S = 7 * 24 * 3600.0
"""A barrier's timeout while the others still compute (a dead process is found by the heartbeat
long before)."""


def add_arguments(ap) -> None:
    """The multi-process flags."""
    g = ap.add_argument_group("across processes and hosts (JAX multi-controller)")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="process 0's address; with --num-processes and --process-id. Without "
                        "the three, a SLURM / Open MPI / Kubernetes job is detected")
    g.add_argument("--num-processes", type=int, default=None, metavar="N")
    g.add_argument("--process-id", type=int, default=None, metavar="I", help="0 .. N-1")
    g.add_argument("--init-timeout", type=int, default=300, metavar="S",
                   help="seconds to wait for the coordinator and every process at the start")
    g.add_argument("--heartbeat-timeout", type=int, default=100, metavar="S",
                   help="seconds after which a silent process counts as dead (the others stop)")


def validate(ap, args) -> None:
    """``ap.error`` on an incomplete or inconsistent set of flags (before JAX starts)."""
    given = [x is not None for x in (args.coordinator, args.num_processes, args.process_id)]
    if any(given) and not all(given):
        ap.error("--coordinator, --num-processes and --process-id go together (all three, or "
                 "none for a single process or a detected cluster)")
    if args.init_timeout <= 0 or args.heartbeat_timeout <= 0:
        ap.error("--init-timeout and --heartbeat-timeout must be positive")
    if all(given):
        try:
            check_processes(args.num_processes, args.process_id)
            parse_coordinator(args.coordinator)
        except ValueError as e:
            ap.error(f"--coordinator/--num-processes/--process-id: {e}")


@dataclass(frozen=True)
class Cluster:
    """This process's place in the job; ``client`` is None for a single process."""

    process_id: int = 0
    num_processes: int = 1
    client: object = None

    @property
    def leader(self) -> bool:
        return self.process_id == 0

    def barrier(self, name: str, timeout_s: float = WAIT_S) -> None:
        """Wait until every process reached ``name`` (each name is used once per run)."""
        if self.client is not None:
            try:
                self.client.wait_at_barrier(f"twipjax/{name}", int(timeout_s * 1000))
            except Exception as e:  # noqa: BLE001 - JaxRuntimeError: a process died or timed out
                raise SystemExit(f"process {self.process_id}: the others did not reach {name!r} "
                                 f"({str(e)[:300]}); rerun every process to resume") from None

    def publish(self, key: str, value: str) -> None:
        if self.client is not None:
            self.client.key_value_set(f"twipjax/{key}", value)

    def read(self, key: str, timeout_s: float = WAIT_S) -> str:
        return self.client.blocking_key_value_get(f"twipjax/{key}", int(timeout_s * 1000))

    def agree(self, name: str, error: str | None) -> None:
        """Every process publishes its error (None: fine) and reads the others'; ``SystemExit``
        on all of them if any failed, so that none waits for a process that left."""
        if self.client is None:
            if error:
                raise SystemExit(error)
            return
        self.publish(f"{name}/{self.process_id}", error or "")
        errors = [(p, self.read(f"{name}/{p}")) for p in range(self.num_processes)]
        first = next(((p, e) for p, e in errors if e), None)
        if first is not None:
            p, e = first
            raise SystemExit(e if p == self.process_id else f"process {p} failed: {e}")

    def allgather(self, x):
        """``x`` (the same shape on every process) stacked over the processes, in process order,
        as a numpy array; a single process: ``x[None]``."""
        import numpy as np

        if self.client is None:
            return np.asarray(x)[None]
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(np.asarray(x), tiled=False))


def detected_cluster():
    """The cluster environment JAX would join on its own (SLURM, Open MPI, Kubernetes), or None."""
    try:
        from jax._src import clusters
    except ImportError:  # pragma: no cover - JAX moved it; then only the flags start a job
        return None
    for env in clusters.ClusterEnv._cluster_types:
        try:
            if not env.opt_in_only_method and env.is_env_present():
                return env
        except Exception:  # noqa: BLE001 - a probe that fails means "not this environment"
            continue
    return None


def wait_for_port(host: str, port: int, timeout_s: float) -> None:
    """Until ``host:port`` accepts a TCP connection; ``SystemExit`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection((host, port), timeout=min(5.0, timeout_s)):
                return
        except OSError as e:
            last = e
        if time.monotonic() >= deadline:
            raise SystemExit(f"the coordinator {host}:{port} is unreachable after {timeout_s:g} s "
                             f"({type(last).__name__}: {last}); start process 0 there first, or "
                             "check --coordinator")
        time.sleep(0.2)


def start(args) -> Cluster:
    """Join the job the flags (or the cluster environment) describe; a single process if neither."""
    import jax

    if args.coordinator is not None:
        n, pid, address = args.num_processes, args.process_id, args.coordinator
        if n == 1:
            return Cluster()
        if pid != 0:
            wait_for_port(*parse_coordinator(address), args.init_timeout)
        kwargs = dict(coordinator_address=address, num_processes=n, process_id=pid)
    else:
        env = detected_cluster()
        if env is None or env.get_process_count() <= 1:
            return Cluster()
        kwargs = {}
        print(f"{env.__name__}: {env.get_process_count()} processes", flush=True)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(**kwargs, initialization_timeout=args.init_timeout,
                               heartbeat_timeout_seconds=args.heartbeat_timeout)
    from jax._src.distributed import global_state

    cluster = Cluster(jax.process_index(), jax.process_count(), global_state.client)
    print(f"process {cluster.process_id} of {cluster.num_processes}: "
          f"{len(jax.local_devices())} local device(s), {len(jax.devices())} in all", flush=True)
    return cluster

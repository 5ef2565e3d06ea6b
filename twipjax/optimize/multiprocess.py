"""How a study's work is split over the processes of a multi-controller JAX job (pure, no I/O).

Notation: a job of ``N`` processes numbered ``0 … N−1`` (``jax.process_index()``); process 0
writes the results. A Monte-Carlo study's chunk ``c`` belongs to process ``c mod N``
(:func:`process_chunks`); a tuning evaluation of ``R`` rows (parameter points × example batches)
is cut into ``N`` contiguous blocks of ``⌈R / N⌉`` rows (:func:`row_block`), each process
evaluates its block, and the blocks gathered in process order are the ``R`` rows one process
would have evaluated, so every reduction over them (a population's ranking, the gradient's mean
over the example batch) sees the same numbers in the same order. Starting the processes, the
barriers and the collectives are the scripts' (``experiments/_multiprocess.py``).
"""

from __future__ import annotations


def check_processes(num_processes: int, process_id: int) -> None:
    """``ValueError`` unless ``0 <= process_id < num_processes`` (integers, ``num_processes >= 1``)."""
    for name, v in (("num_processes", num_processes), ("process_id", process_id)):
        if isinstance(v, bool) or not isinstance(v, int):
            raise ValueError(f"{name} must be an integer, got {v!r}")
    if num_processes < 1:
        raise ValueError(f"num_processes must be at least 1, got {num_processes}")
    if not 0 <= process_id < num_processes:
        raise ValueError(f"process_id {process_id} is outside 0..{num_processes - 1} "
                         f"(num_processes {num_processes})")


def parse_coordinator(address: str) -> tuple[str, int]:
    """``"HOST:PORT"`` -> ``(host, port)``; ``ValueError`` naming what is wrong. An IPv6 host is
    written in brackets, ``[::1]:1234``."""
    host, _, port = str(address).rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if not host or "[" in host or "]" in host:
        raise ValueError(f"coordinator {address!r}: expected HOST:PORT")
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"coordinator {address!r}: the port must be an integer in 1..65535")
    return host, int(port)


def process_chunks(n_chunks: int, num_processes: int, process_id: int) -> range:
    """The chunk indices of process ``process_id``: ``c`` with ``c mod num_processes ==
    process_id``, in increasing order. Every chunk has exactly one owner."""
    check_processes(num_processes, process_id)
    if n_chunks < 0:
        raise ValueError(f"n_chunks must be non-negative, got {n_chunks}")
    return range(process_id, n_chunks, num_processes)


def block_rows(rows: int, num_processes: int) -> int:
    """Rows per process of an ``rows``-row evaluation: ``⌈rows / num_processes⌉`` (the last
    blocks may hold fewer real rows, or none; callers pad them to this size)."""
    check_processes(num_processes, 0)
    if rows < 1:
        raise ValueError(f"rows must be positive, got {rows}")
    return -(-rows // num_processes)


def row_block(rows: int, num_processes: int, process_id: int) -> tuple[int, int]:
    """``(start, stop)``: the rows ``start:stop`` process ``process_id`` evaluates. The blocks of
    processes ``0 … N−1`` in order are ``0:rows`` exactly; a block may be empty (``start ==
    stop``) when ``rows < N``."""
    check_processes(num_processes, process_id)
    block = block_rows(rows, num_processes)
    start = min(process_id * block, rows)
    return start, min(start + block, rows)

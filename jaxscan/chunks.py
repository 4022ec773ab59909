"""A large batch split into equal chunks, one a CPU core, run from threads.

XLA:CPU runs the batch-last observer's scan body (about 200 small kernels an update) one
kernel after another, so two chunks from two threads use both cores where one call of the
whole batch would not (`simulate`'s batch-last path, `jaxscan.segmented`). The members are
independent lanes: a member's result does not depend on the chunking.
"""

from __future__ import annotations

import concurrent.futures
import functools
import os

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["join_chunks", "lane_chunks", "run_chunks", "split_chunks"]


# Members a chunk holds at least before a batch is split (`lane_chunks`). Splitting
# was measured at 256 and 1024 members (faster); below 128 it is not tried: a call's fixed
# cost an update (its ~200 kernel launches) is the same for 1 lane as for 64.
_MIN_CHUNK = 64


def _cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def lane_chunks(batch: int) -> list[np.ndarray]:
    """Member indices of each chunk: as many equal chunks as CPU cores (at least
    `_MIN_CHUNK` members each, one chunk on an accelerator), the last padded by repeating
    the last member so that every chunk has one shape (one compilation)."""
    workers = 1
    if jax.default_backend() == "cpu":
        workers = max(1, min(_cpu_count(), batch // _MIN_CHUNK))
    size = -(-batch // workers)
    index = np.minimum(np.arange(workers * size), batch - 1)
    return [index[k * size : (k + 1) * size] for k in range(workers)]


def split_chunks(tree, chunks: list[np.ndarray]) -> list:
    """`tree`'s members (leading axis) at each chunk's indices (`lane_chunks`), as one
    jitted gather: indexing op by op cost 1.5 ms a chunk for the keys and 6.5 ms for an
    `InitialError`, on the calling thread (batch 1024, measured). None leaves stay None."""
    if len(chunks) == 1 and np.array_equal(chunks[0], np.arange(len(chunks[0]))):
        return [tree]
    return _split_jit(tree, jnp.asarray(np.stack(chunks)))


@jax.jit
def _split_jit(tree, index):
    return [jax.tree.map(functools.partial(_rows, row=row), tree) for row in index]


def _rows(x, row):
    return x[row]


def join_chunks(parts: list, batch: int):
    """The chunks' results (leading axis: their members) concatenated and cut to the
    first `batch` members (the padding repeats the last one), as one jitted call."""
    if len(parts) == 1 and jax.tree.leaves(parts[0])[0].shape[0] == batch:
        return parts[0]
    return _join_jit(parts, batch)


@functools.partial(jax.jit, static_argnums=1)
def _join_jit(parts, batch: int):
    return jax.tree.map(lambda *leaves: jnp.concatenate(leaves)[:batch], *parts)


def run_chunks(fn, chunks, *per_chunk):
    """fn(chunk, *per_chunk[k]) for every chunk: in threads when there are several (a
    call releases the GIL while XLA runs it), results in chunk order."""
    args = [(chunk, *(values[k] for values in per_chunk)) for k, chunk in enumerate(chunks)]
    if len(chunks) == 1:
        return [jax.block_until_ready(fn(*args[0]))]
    with concurrent.futures.ThreadPoolExecutor(len(chunks)) as pool:
        futures = [pool.submit(lambda a: jax.block_until_ready(fn(*a)), a) for a in args]
        return [future.result() for future in futures]

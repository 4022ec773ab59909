"""Batched runs across devices and in resumable chunks (THESIS-NOTES "Design guidance").

Three pieces, each usable alone:

- `sharded_map(fn, batched, shared)` runs `fn` over the batch axis of `batched`, split across
  every JAX device: a 1-D `jax.sharding.Mesh` with axis "batch", the inputs placed with
  `NamedSharding` (batch axis split, `shared` replicated) and `jax.shard_map`, so each device
  runs `fn` on its own slice and nothing is exchanged between devices. The batch is padded to
  a multiple of the device count (repeating its last member) and the padding dropped. The
  same call uses one CPU, 8 GPUs, or the devices of several hosts after
  `jax.distributed.initialize()` (see `device_mesh`).
- `simulate_cases` (different scenarios, each with its own gains, one static structure) and
  `simulate_initial_errors` (one scenario, a batch of initial errors: the sweep of 4.2.6) are
  `jaxscan.simulate`'s batched runs on top of it.
- `run_chunks(compute, n_items, chunk_size, directory)` computes a long batch chunk by chunk,
  saves each finished chunk atomically as `directory/chunk_0003.npz` and, with `resume=True`,
  skips the chunks already there: an interrupted run loses no finished chunk and recomputes
  none. A tqdm bar shows the items done and the ETA. With several processes
  (`initialize_distributed`, tests/test_sweep_distributed.py: two local CPU processes) only
  process 0 writes and all of them return the whole result.

Sharding changes where a member runs, not what it computes: with 2 devices each runs a batch
of another shape, which XLA:CPU vectorises differently, so a member's floats agree with the
single-device run to rounding (1e-14 relative measured in float64 on a 2-core x86-64 CPU),
not always bit for bit; counts and flags are equal (tests/test_batch.py compares 1 and 2
devices).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxscan import _files
from jaxscan import observer as obs
from jaxscan import simulate as sim

AXIS = "batch"

# Room for this many updates per simulated second is given first; a batch that needs more
# (update_overflow) is run once more with the exact count. A 0.1 m cube at 0.5 m gives
# 680-930 updates a second (1-3 faces visible): about 35 a revolution of 28 ms.
UPDATES_PER_SECOND_GUESS = 1280


def device_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D device mesh with the axis "batch" over `devices` (default: `jax.devices()`).

    Several hosts: call `initialize_distributed()` (`jax.distributed.initialize()`) in every
    process before any other JAX call; `jax.devices()` then lists the devices of all
    processes, the mesh spans them, and every process runs the same program on the same
    inputs (results are gathered on each).
    """
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("device_mesh: no devices")
    return Mesh(np.array(devices), (AXIS,))


def initialize_distributed(environ: Mapping[str, str] | None = None) -> None:
    """Join a multi-process run: `jax.distributed.initialize()`, before any other JAX call.

    The coordinator comes from `JAX_COORDINATOR_ADDRESS` (host:port of process 0) or from the
    cluster (SLURM, Open MPI, ...); the process count and this process's index from
    `JAX_NUM_PROCESSES` and `JAX_PROCESS_ID` where set (JAX itself reads only the address
    from the environment), else from the cluster. On CPUs the processes exchange data through
    gloo (`jax_cpu_collectives_implementation`, JAX's default).

    Arguments:
        environ: the environment to read (default `os.environ`).
    Raises:
        ValueError: a variable that is not an integer (the message names it), or a
            coordinator, count or index that JAX cannot find.
    """
    environ = os.environ if environ is None else environ
    given = {}
    for variable, argument in (
        ("JAX_NUM_PROCESSES", "num_processes"),
        ("JAX_PROCESS_ID", "process_id"),
    ):
        text = environ.get(variable)
        if text is None:
            continue
        try:
            given[argument] = int(text)
        except ValueError:
            raise ValueError(f"{variable} = {text!r}: must be an integer") from None
    jax.distributed.initialize(**given)


def batch_size(tree) -> int:
    """The common leading-axis length B of the array leaves of `tree`."""
    shapes = [np.shape(leaf) for leaf in jax.tree.leaves(tree) if _is_array(leaf)]
    sizes = {shape[0] if shape else 0 for shape in shapes}
    if len(sizes) != 1 or 0 in sizes:
        raise ValueError(
            f"batch: array leaves must share one leading (batch) axis > 0, got shapes {shapes}"
        )
    return sizes.pop()


def _is_array(leaf) -> bool:
    return isinstance(leaf, np.ndarray | np.generic | jax.Array)


def _is_key(leaf) -> bool:
    return isinstance(leaf, jax.Array) and jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key)


@dataclasses.dataclass(frozen=True)
class _Encoding:
    """How to rebuild a pytree from its leaves: the treedef and, per leaf, the PRNG
    implementation of a typed key (whose raw uint32 data is what gets placed) or None."""

    treedef: Any
    key_impls: tuple


def _encode(tree) -> tuple[list, _Encoding]:
    leaves, treedef = jax.tree.flatten(tree)
    data = [jax.random.key_data(leaf) if _is_key(leaf) else leaf for leaf in leaves]
    impls = tuple(jax.random.key_impl(leaf) if _is_key(leaf) else None for leaf in leaves)
    return data, _Encoding(treedef, impls)


def _decode(data: list, encoding: _Encoding):
    leaves = [
        leaf if impl is None else jax.random.wrap_key_data(leaf, impl=impl)
        for leaf, impl in zip(data, encoding.key_impls, strict=True)
    ]
    return jax.tree.unflatten(encoding.treedef, leaves)


def _place(x, mesh: Mesh, spec: PartitionSpec) -> jax.Array:
    """A global array on `mesh` built from a host value that every process holds whole."""
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, NamedSharding(mesh, spec), lambda i: x[i])


def _pad(x: np.ndarray, pad: int) -> np.ndarray:
    return x if pad == 0 else np.concatenate([x, np.repeat(x[-1:], pad, axis=0)], axis=0)


def _to_host(tree):
    """The arrays of `tree` as NumPy arrays, whole on every process (gathered from every
    process's devices when the mesh spans several)."""
    leaves = jax.tree.leaves(tree)
    if all(leaf.is_fully_addressable for leaf in leaves):
        return jax.tree.map(np.asarray, tree)
    from jax.experimental import multihost_utils

    # The gather is a collective (gloo on CPUs), which fails unless every process enters it
    # within 30 s: first wait for the slowest at the coordination service (see _rendezvous).
    _rendezvous("gather")
    return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))


# How long a process waits for the others at a rendezvous: a process that compiles a program
# the others loaded from the persistent cache (on CPUs JAX 0.10.1 keys a cache entry by the
# process's own devices and only process 0 writes, so every other process compiles every
# time), or a slower host. A dead process ends the wait: JAX's coordination service reports
# it to the others (at once when it is process 0, the service's host: measured).
_RENDEZVOUS_TIMEOUT_MS = 3600 * 1000
_rendezvous_count = itertools.count()


def _rendezvous(name: str) -> None:
    """Wait until every process has reached the same call (a barrier of the coordination
    service of `jax.distributed`, not an XLA collective: no time limit of its own beyond
    `_RENDEZVOUS_TIMEOUT_MS`). Every process must make the same calls in the same order."""
    from jax._src import distributed

    client = distributed.global_state.client
    if client is None or jax.process_count() == 1:
        return
    client.wait_at_barrier(f"jaxscan/{next(_rendezvous_count)}/{name}", _RENDEZVOUS_TIMEOUT_MS)


def _from_process_zero(name: str, text: str) -> str:
    """Process 0's `text` on every process (through the coordination service's key-value
    store); `text` itself with one process. The same call order rule as `_rendezvous`."""
    from jax._src import distributed

    client = distributed.global_state.client
    if client is None or jax.process_count() == 1:
        return text
    key = f"jaxscan/{next(_rendezvous_count)}/{name}"
    if jax.process_index() == 0:
        client.key_value_set(key, text)
    return client.blocking_key_value_get(key, _RENDEZVOUS_TIMEOUT_MS)


@eqx.filter_jit
def _sharded_call(fn, mesh, batched, batched_encoding, shared, shared_encoding):
    batched_arrays, batched_static = eqx.partition(batched, eqx.is_array)
    shared_arrays, shared_static = eqx.partition(shared, eqx.is_array)

    def local(batched_part, shared_part):
        members = _decode(eqx.combine(batched_part, batched_static), batched_encoding)
        common = _decode(eqx.combine(shared_part, shared_static), shared_encoding)
        return fn(members, common)

    spec = PartitionSpec(AXIS)
    # check_vma off: the members' scans and gathers are per device, nothing is replicated
    # out of them that the checker would need to track.
    return jax.shard_map(
        local, mesh=mesh, in_specs=(spec, PartitionSpec()), out_specs=spec, check_vma=False
    )(batched_arrays, shared_arrays)


def sharded_map(fn: Callable[[Any, Any], Any], batched, shared=None, *, mesh: Mesh | None = None):
    """`fn(batch_slice, shared)` over the leading axis of `batched`, split across devices.

    Arguments:
        fn: a pure function of (a slice of `batched`, `shared`) returning a pytree of arrays
            that all carry the slice's leading axis. It must hash and compare equal across
            calls (a module-level function or a frozen dataclass) for compiles to be reused.
        batched: pytree whose array leaves share a leading axis B (typed PRNG keys allowed;
            non-array leaves are static).
        shared: pytree given whole to every device (replicated).
        mesh: the device mesh, default `device_mesh()` (all devices).
    Returns:
        `fn`'s output for the whole batch as NumPy arrays with leading axis B (gathered on
        every process when the mesh spans several hosts).
    """
    mesh = device_mesh() if mesh is None else mesh
    n = batch_size(batched)
    pad = -n % mesh.size
    batched_data, batched_encoding = _encode(batched)
    shared_data, shared_encoding = _encode(shared)
    split, whole = PartitionSpec(AXIS), PartitionSpec()
    batched_data = [
        _place(_pad(np.asarray(x), pad), mesh, split) if _is_array(x) else x for x in batched_data
    ]
    shared_data = [_place(x, mesh, whole) if _is_array(x) else x for x in shared_data]
    out = _sharded_call(fn, mesh, batched_data, batched_encoding, shared_data, shared_encoding)
    return jax.tree.map(lambda x: x[:n], _to_host(out))


def stack(trees: Sequence[Any]):
    """Stack pytrees of one structure along a new leading axis (NumPy on the host)."""
    if not trees:
        raise ValueError("stack: nothing to stack")
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def default_max_updates(duration: float) -> int:
    """A first guess of the observer scan's length for `duration` seconds (multiple of 64)."""
    return 64 * max(1, math.ceil(UPDATES_PER_SECOND_GUESS * duration / 64))


def exact_max_updates(n_updates) -> int:
    """The scan length that holds `n_updates` (the largest of a batch), a multiple of 64."""
    return 64 * max(1, math.ceil(int(np.max(n_updates)) / 64))


@dataclasses.dataclass(frozen=True)
class _Cases:
    """`sharded_map` function of `simulate_cases`: one (scenario, gains) per member."""

    save: str
    save_every: int
    max_updates: int

    def __call__(self, members, _shared):
        def one(scenario, gains):
            truth, measured, _ = sim.prepare(scenario)
            return sim.observe(
                scenario,
                gains,
                truth,
                measured,
                save=self.save,
                save_every=self.save_every,
                max_updates=self.max_updates,
            )

        return jax.vmap(one)(*members)


def simulate_cases(
    scenarios: Sequence[sim.Scenario],
    gains: Sequence[obs.Gains],
    *,
    save: sim.SaveMode = "summary",
    save_every: int = 64,
    max_updates: int | None = None,
    mesh: Mesh | None = None,
) -> sim.SimResult:
    """Run scenarios that share one static structure (scanner, n_steps, mesh shapes, noise
    model present or not, observer settings), each with its own gains, as one batch split
    across devices; like `simulate.simulate_many` with per-scenario gains.

    Arguments:
        scenarios, gains: B scenarios and B Gains.
        save, save_every: as in `simulate.simulate` ("full" is not offered: its per-step
            arrays are the size of the run).
        max_updates: static length of the observer scan; None: a guess from the duration
            (`default_max_updates`), repeated with the exact count if any member overflows.
    Returns:
        SimResult of NumPy arrays with leading axis B (same member order).
    """
    if save not in ("decimated", "summary"):
        raise ValueError(f"simulate_cases: save = {save!r}: allowed 'decimated', 'summary'")
    if len(scenarios) != len(gains) or not scenarios:
        raise ValueError(
            f"simulate_cases: {len(scenarios)} scenarios and {len(gains)} gains: must be equal, > 0"
        )
    members = (stack(scenarios), stack(gains))
    duration = max(s.duration for s in scenarios)
    length = default_max_updates(duration) if max_updates is None else max_updates
    result = sharded_map(_Cases(save, save_every, length), members, mesh=mesh)
    if max_updates is None and np.any(result.summary.update_overflow):
        length = exact_max_updates(result.summary.n_updates)
        result = sharded_map(_Cases(save, save_every, length), members, mesh=mesh)
    return result


@dataclasses.dataclass(frozen=True)
class _InitialErrors:
    """`sharded_map` function of `simulate_initial_errors`: one initial error per member."""

    save: str
    save_every: int
    max_updates: int

    def __call__(self, initial_errors, shared):
        scenario, gains = shared
        return sim.simulate_batch(
            scenario,
            gains,
            initial_errors=initial_errors,
            save=self.save,
            save_every=self.save_every,
            max_updates=self.max_updates,
        )


def simulate_initial_errors(
    scenario: sim.Scenario,
    gains: obs.Gains,
    initial_errors: sim.InitialError,
    *,
    max_updates: int,
    save: sim.SaveMode = "summary",
    save_every: int = 64,
    mesh: Mesh | None = None,
) -> sim.SimResult:
    """`simulate.simulate_batch` over a batch of initial errors (leading axis B on each field),
    split across devices. Every member uses the scenario's noise key, so all see the same
    measured ranges and differ only in their initial estimate.

    Arguments:
        max_updates: static length of the observer scan (the same for every member; with one
            noise key every member has the same number of updates, see `count_updates`).
    Returns:
        SimResult of NumPy arrays with leading axis B.
    """
    return sharded_map(
        _InitialErrors(save, save_every, max_updates), initial_errors, (scenario, gains), mesh=mesh
    )


def count_updates(scenario: sim.Scenario) -> int:
    """Number of update steps (target flags c) of the scenario with its own noise key."""
    _, _, is_target = sim.prepare(scenario)
    return int(np.sum(np.asarray(is_target)))


class ChunkStats(eqx.Module):
    """What `run_chunks` did: the chunk indices computed now and those found on disk."""

    computed: tuple[int, ...] = eqx.field(static=True)
    skipped: tuple[int, ...] = eqx.field(static=True)


def chunk_path(directory: str | Path, index: int) -> Path:
    """`directory/chunk_0003.npz`: where chunk `index` is saved."""
    return Path(directory) / f"chunk_{index:04d}.npz"


def run_chunks(
    compute: Callable[[int, int], dict[str, np.ndarray]],
    n_items: int,
    chunk_size: int,
    directory: str | Path,
    *,
    fingerprint: str = "",
    resume: bool = False,
    progress: bool = True,
    description: str = "chunks",
    on_chunk: Callable[[int], None] | None = None,
) -> tuple[dict[str, np.ndarray], ChunkStats]:
    """Compute items [0, n_items) in chunks, each saved atomically when it is finished.

    Arguments:
        compute: `compute(start, stop)` -> dict of arrays, each with leading axis
            stop - start (the results of items start..stop-1).
        n_items: total number of items.
        chunk_size: items a chunk (the last one may be shorter).
        directory: where `chunk_0000.npz`, ... and `chunks.json` (the manifest) are written.
        fingerprint: identifies the computation (e.g. a hash of its configuration); a resume
            with another fingerprint, chunk size or item count is refused.
        resume: skip chunks already saved. Without it, a directory holding chunks is refused
            rather than overwritten.
        progress: show a tqdm bar (items done, rate, ETA).
        on_chunk: called with each chunk index after it is saved (a test hook).

    Several processes (`initialize_distributed`): every process calls it with the same
    arguments and `compute` returns each chunk whole on every process (`sharded_map`); only
    process 0 writes, every process skips the chunks process 0 found (so with `resume` the
    folder must be one all hosts see), and each returns once every chunk is saved.
    Returns:
        (dict of the concatenated arrays, leading axis n_items; ChunkStats).
    Raises:
        ValueError: bad sizes, or a directory that does not match (see `resume`).
    """
    if not (isinstance(n_items, int) and n_items >= 1):
        raise ValueError(f"run_chunks: n_items = {n_items!r}: must be an int >= 1")
    if not (isinstance(chunk_size, int) and chunk_size >= 1):
        raise ValueError(f"run_chunks: chunk_size = {chunk_size!r}: must be an int >= 1")
    directory = Path(directory)
    n_chunks = -(-n_items // chunk_size)
    manifest = {"fingerprint": fingerprint, "n_items": n_items, "chunk_size": chunk_size}
    _check_manifest(directory, manifest, resume)
    writer = jax.process_index() == 0
    if writer:
        _files.write_json(directory / "chunks.json", manifest)
    done = [i for i in range(n_chunks) if chunk_path(directory, i).exists()] if resume else []
    # The writer's listing on every process: each must skip the same chunks, or they would
    # run different programs and wait on each other.
    done = json.loads(_from_process_zero("run_chunks/done", json.dumps(done)))
    bar = None
    if progress:
        from tqdm.auto import tqdm

        finished = sum(min(chunk_size, n_items - i * chunk_size) for i in done)
        bar = tqdm(total=n_items, initial=finished, unit="item", desc=description)
    computed, parts = [], {}
    try:
        for index in range(n_chunks):
            if index in done:
                continue
            start, stop = index * chunk_size, min(n_items, (index + 1) * chunk_size)
            arrays = {k: np.asarray(v) for k, v in compute(start, stop).items()}
            parts[index] = arrays
            for name, value in arrays.items():
                if value.shape[:1] != (stop - start,):
                    raise ValueError(
                        f"run_chunks: compute({start}, {stop})[{name!r}] has shape "
                        f"{value.shape}: its leading axis must be {stop - start}"
                    )
            if writer:
                _files.write_npz(chunk_path(directory, index), start=start, stop=stop, **arrays)
            computed.append(index)
            if bar is not None:
                bar.update(stop - start)
            if on_chunk is not None:
                on_chunk(index)
    finally:
        if bar is not None:
            bar.close()
    # Every process returns once the writer has saved every chunk.
    _rendezvous("run_chunks/saved")
    # The chunks computed now from memory (every process holds them whole; only the writer
    # saved them), the resumed ones from the folder.
    for index in done:
        parts[index] = _load_chunk(directory, index)
    return _concatenate([parts[i] for i in range(n_chunks)]), ChunkStats(
        tuple(computed), tuple(done)
    )


def _check_manifest(directory: Path, manifest: dict, resume: bool) -> None:
    existing = sorted(directory.glob("chunk_*.npz"))
    path = directory / "chunks.json"
    if not existing:
        return
    if not resume:
        raise ValueError(
            f"{directory} already holds {len(existing)} finished chunk(s): pass --resume "
            "to continue that run, or choose another output folder"
        )
    try:
        saved = json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        raise ValueError(
            f"{path}: missing or unreadable: cannot check what the chunks hold"
        ) from None
    for key, value in manifest.items():
        if saved.get(key) != value:
            raise ValueError(
                f"{path}: {key} = {saved.get(key)!r} but this run has {value!r}: the chunks "
                "belong to another computation (choose another output folder)"
            )


def _load_chunk(directory: str | Path, index: int) -> dict[str, np.ndarray]:
    """The arrays of a saved chunk (without start/stop)."""
    with np.load(chunk_path(directory, index)) as data:
        return {k: data[k] for k in data.files if k not in ("start", "stop")}


def _concatenate(parts: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([p[k] for p in parts], axis=0) for k in parts[0]}


def assemble_chunks(directory: str | Path, n_chunks: int) -> dict[str, np.ndarray]:
    """Concatenate `chunk_0000.npz` ... `chunk_{n_chunks-1}.npz` (without start/stop)."""
    return _concatenate([_load_chunk(directory, index) for index in range(n_chunks)])


# The variants that read only the mean of `ObserverConfig.bias_model` (`compensate_bias`):
# a zero model leaves their ranges as measured, bit for bit. gauss_newton also weighs its
# rows by the model's sigma, which a zero model would change.
_BIAS_MEAN_ONLY = ("thesis", "recursive", "robust", "ekf")


def with_noise_model(scenario: sim.Scenario, bias_compensation: bool = False) -> sim.Scenario:
    """The scenario with `noise=None` replaced by a noise model that adds exactly nothing.

    Mean and standard deviation polynomials zero, no surface walk, no drop-outs, the
    scanner's [r_min, r_max]: measured = r + 0 + 0 z + 0 = r bit for bit, so the measured
    ranges (and everything after them) equal the noise-free run's. Noise-free and noisy
    scenarios then share one pytree structure, and one compile (`simulate_cases`).

    `bias_compensation`: the configuration asks for it (`[observer] bias_compensation`),
    which a noise-free one builds as no bias model: the observer then gets the same zero
    model, whose compensation leaves every range as measured (bit for bit), so that it
    shares the noisy cases' compile too. Only for the variants that read nothing but the
    model's mean (`_BIAS_MEAN_ONLY`; not gauss_newton, whose row weights are its sigma).
    """
    if scenario.noise is not None:
        return scenario
    from jaxscan import noise as noise_lib

    dtype = scenario.motion.S.dtype
    zero = noise_lib.NoiseModel(
        a=np.zeros((5, 5)),
        b=np.zeros((5, 5)),
        dropout_range=np.inf,
        walk_step=0.0,
        r_min=scenario.scanner.r_min,
        r_max=scenario.scanner.r_max,
    )
    zero = jax.tree.map(lambda x: jnp.asarray(x, dtype), zero)
    scenario = eqx.tree_at(lambda s: s.noise, scenario, zero, is_leaf=lambda x: x is None)
    observer = scenario.observer
    if bias_compensation and observer.bias_model is None and observer.variant in _BIAS_MEAN_ONLY:
        observer = eqx.tree_at(lambda o: o.bias_model, observer, zero, is_leaf=lambda x: x is None)
        scenario = eqx.tree_at(lambda s: s.observer, scenario, observer)
    return scenario

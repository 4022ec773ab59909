"""`jaxscan sweep --distributed` in two local CPU processes (jaxscan.batch.run_chunks and
initialize_distributed): a run whose writer is killed after its first chunk is finished by
`--resume` with no chunk lost or computed twice, and its grid equals the single-process one.

The processes find each other as on two hosts without a cluster manager (README, "Experiments
and sweeps"): JAX_COORDINATOR_ADDRESS=localhost:PORT, JAX_NUM_PROCESSES=2, JAX_PROCESS_ID=0/1,
gloo CPU collectives, one CPU device each, so the device mesh spans both processes. The sweep
is tests/test_sweep.py's DATA (thesis observer, 3 x 2 cells, chunks of 2, 0.3 s).

Time goes to compiling: process 1 compiles the sweep program on each launch (on CPUs JAX
0.10.1 serves the compilation cache to process 0 only, jaxscan.batch), 40-70 s a launch on the
shared 2-core machine at load 5-6; so the module launches twice (87 s alone, quiet machine).
"""

import os
import re
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from experiments import sweep
from jaxscan import batch
from tests.test_sweep import DATA

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT_S = 240


def _why_not() -> str | None:
    """Why two JAX CPU processes cannot run here, or None."""
    from jax._src.lib import xla_client

    if not hasattr(xla_client._xla, "make_gloo_tcp_collectives"):
        return "this jaxlib has no gloo CPU collectives (multi-process CPU runs)"
    try:
        with socket.socket() as probe:
            probe.bind(("localhost", 0))
    except OSError as error:
        return f"no localhost TCP port for the coordinator: {error}"
    return None


two_processes = pytest.mark.skipif(_why_not() is not None, reason=str(_why_not()))

# Process 0 of the interrupted run: the real command, paused once its first chunk is saved
# (inside run_chunks' on_chunk hook), where the test kills it with SIGKILL.
_PAUSED = textwrap.dedent(
    """
    import sys, time
    import jax
    from experiments import sweep
    from jaxscan import batch

    run_chunks = batch.run_chunks

    def pause_after_first(index):
        if index == 0 and jax.process_index() == 0:
            time.sleep(600)

    def paused(*args, **kwargs):
        return run_chunks(*args, **{**kwargs, "on_chunk": pause_after_first})

    batch.run_chunks = paused
    sys.exit(sweep.main(sys.argv[1:]))
    """
)


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("localhost", 0))
        return probe.getsockname()[1]


def _start(config: Path, out: Path, *extra: str, paused: bool = False) -> list[subprocess.Popen]:
    """Processes 0 and 1 of `python -m experiments.sweep --distributed` (process 0 with the
    pause above when `paused`)."""
    port = _free_port()
    arguments = ["--config", str(config), "--out", str(out), "--distributed", "--no-progress"]
    processes = []
    # stderr into files, not pipes: a pipe nobody reads while the test waits for the first
    # chunk fills up (64 KB: XLA prints two 3-KB lines for each program it loads from a warm
    # compilation cache, jax-ml/jax#38445), and the process then blocks writing to it.
    for index in range(2):
        env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}  # one device each
        env.update(
            JAX_PLATFORMS="cpu",
            JAX_CPU_COLLECTIVES_IMPLEMENTATION="gloo",
            JAX_COORDINATOR_ADDRESS=f"localhost:{port}",
            JAX_NUM_PROCESSES="2",
            JAX_PROCESS_ID=str(index),
        )
        command = ["-c", _PAUSED] if paused and index == 0 else ["-m", "experiments.sweep"]
        log = out.parent / f"{out.name}-stderr-{port}-{index}.txt"
        with open(log, "w") as stderr:
            process = subprocess.Popen(
                [sys.executable, *command, *arguments, *extra],
                cwd=ROOT,
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=stderr,
            )
        process.stderr_log = log
        processes.append(process)
    return processes


def _stderr(process: subprocess.Popen) -> str:
    """What the process wrote to stderr so far."""
    return process.stderr_log.read_text(errors="replace")


def _finish(processes: list[subprocess.Popen], timeout_s: float = TIMEOUT_S) -> list[str]:
    """Wait for both; their stderr texts. Kills both on a timeout (then fails)."""
    errors = []
    deadline = time.monotonic() + timeout_s
    try:
        for process in processes:
            process.wait(timeout=max(1.0, deadline - time.monotonic()))
            errors.append(_stderr(process))
    except subprocess.TimeoutExpired:
        _kill(processes)
        tails = [_stderr(p)[-2000:] for p in processes]
        pytest.fail(f"the two sweep processes did not finish in {timeout_s} s: {tails}")
    return errors


def _kill(processes: list[subprocess.Popen]) -> None:
    for process in processes:
        if process.poll() is None:
            process.kill()
    for process in processes:
        process.wait()


def _chunks(errors: list[str]) -> list[tuple[int, int]]:
    """(computed, resumed) from each process's last line."""
    found = [re.search(r"(\d+) chunk\(s\) computed, (\d+) resumed", e) for e in errors]
    assert all(found), [e[-2000:] for e in errors]
    return [(int(m.group(1)), int(m.group(2))) for m in found]


def _grid(out: Path) -> dict[str, np.ndarray]:
    """sweep.npz's arrays but the configuration text."""
    with np.load(out / "sweep.npz") as saved:
        return {name: saved[name] for name in saved.files if name != "config_toml"}


@pytest.fixture(scope="module")
def config(tmp_path_factory):
    path = tmp_path_factory.mktemp("distributed") / "sweep.toml"
    path.write_text(tomli_w.dumps(DATA))
    return path


@two_processes
def test_killed_process_then_resume_completes_the_single_process_grid(config, tmp_path):
    """One interrupted launch and its resume (two launches, not three: each costs 40-70 s
    of compiling). The resumed grid is checked against the single-process one; chunk 0,
    computed before the kill, is read back bit for bit."""
    chunks = tmp_path / "chunks"
    processes = _start(config, tmp_path, paused=True)
    try:
        deadline = time.monotonic() + TIMEOUT_S
        while not batch.chunk_path(chunks, 0).exists():
            if any(p.poll() is not None for p in processes) or time.monotonic() > deadline:
                _kill(processes)
                tails = [_stderr(p)[-2000:] for p in processes]
                pytest.fail(f"no first chunk: {tails}")
            time.sleep(0.05)
        processes[0].send_signal(signal.SIGKILL)  # the writer, paused after chunk 0
        processes[0].wait()
        # Process 1 waits for process 0 before chunk 1's gather; with the coordinator gone
        # JAX ends it (an abort, within a second measured).
        try:
            processes[1].wait(timeout=60)
        except subprocess.TimeoutExpired:
            pytest.fail("process 1 went on after process 0, the coordinator, was killed")
    finally:
        _kill(processes)
    assert processes[0].returncode == -signal.SIGKILL and processes[1].returncode != 0
    assert sorted(p.name for p in chunks.glob("chunk_*.npz")) == ["chunk_0000.npz"]
    assert not (tmp_path / "sweep.npz").exists()
    first = batch.chunk_path(chunks, 0).stat().st_mtime_ns
    with np.load(batch.chunk_path(chunks, 0)) as saved:
        chunk_zero = {name: saved[name] for name in saved.files}

    errors = _finish(_start(config, tmp_path, "--resume"))
    assert "on 2 device(s), process 0 of 2" in errors[0]
    assert "on 2 device(s), process 1 of 2" in errors[1]
    # Chunk 0 read back, not recomputed (nor rewritten); chunks 1 and 2 computed once each.
    assert _chunks(errors) == [(2, 1), (2, 1)]
    assert batch.chunk_path(chunks, 0).stat().st_mtime_ns == first
    with np.load(batch.chunk_path(chunks, 0)) as saved:
        for name in saved.files:
            np.testing.assert_array_equal(saved[name], chunk_zero[name], err_msg=name)
    names = sorted(p.name for p in chunks.glob("chunk_*.npz"))
    assert names == ["chunk_0000.npz", "chunk_0001.npz", "chunk_0002.npz"]
    # One process, one device (tests/test_sweep.py's compiled program): each device ran a
    # batch of 1 there against 2 here, which XLA:CPU vectorises differently, so floats agree
    # to rounding (3.5e-15 relative measured), counts and flags exactly (jaxscan.batch).
    spec, simulation, _ = sweep.sweep_from_dict(DATA)
    one = sweep.run_sweep(simulation, spec, tmp_path / "one", progress=False)
    grid = _grid(tmp_path)
    assert set(grid) == {k for k, v in one.items() if isinstance(v, np.ndarray)} - {"config_toml"}
    for name, value in grid.items():
        if value.dtype.kind == "f":
            np.testing.assert_allclose(value, one[name], rtol=1e-12, atol=1e-13, err_msg=name)
        else:
            np.testing.assert_array_equal(value, one[name], err_msg=name)
    assert int(grid["n_updates"].min()) > 0 and np.isfinite(grid["settling_size_s"]).any()


def test_process_count_and_index_variables_are_checked():
    with pytest.raises(ValueError, match="JAX_NUM_PROCESSES = 'two': must be an integer"):
        batch.initialize_distributed({"JAX_NUM_PROCESSES": "two", "JAX_PROCESS_ID": "0"})
    with pytest.raises(ValueError, match="JAX_PROCESS_ID = '': must be an integer"):
        batch.initialize_distributed({"JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": ""})

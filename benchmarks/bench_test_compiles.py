"""Where the test suite's time goes: JAX's compile events of every test (issue 19).

    python benchmarks/bench_test_compiles.py [--out benchmarks/results] [PYTEST ARGS...]

runs the README's test command (`python -m pytest -q`, its workers as configured) with this
file loaded as a pytest plugin in every worker, which records JAX's duration events
(`jax.monitoring`: tracing, lowering to MLIR, XLA's backend compile, persistent-cache
retrievals and the compile time they saved) under the id of the test that caused them; then
writes `test_compiles.md` / `.json`: the totals, and per test its wall time (JUnit XML), its
compile seconds and how many programs it compiled, slowest first.

What it answers: whether the suite is compile-bound (a new XLA program is 5-60 s on the
2-core machine), which tests compile most, and how much the run's shared compilation cache
saves (tests/conftest.py) - i.e. how many tests share a program. Events in a `jaxscan`
subprocess a test starts are not seen (that process has its own JAX); their time is in the
test's wall time only.
"""

from __future__ import annotations

import argparse
import collections
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ElementTree
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EVENTS_VARIABLE = "JAXSCAN_BENCH_COMPILE_EVENTS"
TRACE = "/jax/core/compile/jaxpr_trace_duration"
LOWER = "/jax/core/compile/jaxpr_to_mlir_module_duration"
COMPILE = "/jax/core/compile/backend_compile_duration"
SAVED = "/jax/compilation_cache/compile_time_saved_sec"
RETRIEVAL = "/jax/compilation_cache/cache_retrieval_time_sec"

# --------------------------------------------------------------------------- the plugin
# Loaded by pytest (`-p bench_test_compiles`, this folder on PYTHONPATH) in every worker when
# the variable names a folder: one JSON line an event, one file a process.
_current = {"test": "(collection and fixtures outside tests)"}


def _listener(event: str, duration: float, **_: object) -> None:
    _events_file.write(json.dumps({"test": _current["test"], "event": event, "s": duration}))
    _events_file.write("\n")
    _events_file.flush()


if os.environ.get(EVENTS_VARIABLE) and "pytest" in sys.modules:
    import jax
    import pytest

    _events_file = open(  # noqa: SIM115 - open for the life of the process
        Path(os.environ[EVENTS_VARIABLE]) / f"events-{os.getpid()}.jsonl", "a"
    )
    jax.monitoring.register_event_duration_secs_listener(_listener)

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(item, nextitem):
        _current["test"] = item.nodeid
        yield
        _current["test"] = "(between tests)"


# --------------------------------------------------------------------------- the script


def _wall_times(junit: Path) -> dict[str, float]:
    """Test id -> wall seconds (setup, call and teardown) from pytest's JUnit XML."""
    times = {}
    for case in ElementTree.parse(junit).getroot().iter("testcase"):
        module = case.get("classname", "").replace(".", "/")
        times[f"{module}.py::{case.get('name')}"] = float(case.get("time", 0.0))
    return times


def summarize(events_dir: Path, junit: Path) -> dict:
    per_test: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    programs: collections.Counter = collections.Counter()
    for path in events_dir.glob("events-*.jsonl"):
        for line in path.read_text().splitlines():
            try:
                event = json.loads(line)
            except json.JSONDecodeError:  # a worker killed mid-line
                continue
            per_test[event["test"]][event["event"]] += event["s"]
            if event["event"] == COMPILE:
                programs[event["test"]] += 1
    walls = _wall_times(junit)
    totals = collections.Counter()
    for counter in per_test.values():
        totals.update(counter)
    rows = []
    for test in set(per_test) | set(walls):
        counter = per_test.get(test, collections.Counter())
        rows.append(
            {
                "test": test,
                "wall_s": walls.get(test),
                "compile_s": counter[COMPILE],
                "trace_s": counter[TRACE],
                "lower_s": counter[LOWER],
                "programs": programs[test],
                "cache_saved_s": counter[SAVED],
            }
        )
    rows.sort(key=lambda r: -(r["compile_s"] + r["trace_s"] + r["lower_s"]))
    return {
        "totals": {
            "tests": len(walls),
            "wall_s_sum": sum(walls.values()),
            "compile_s": totals[COMPILE],
            "trace_s": totals[TRACE],
            "lower_s": totals[LOWER],
            "programs": sum(programs.values()),
            "cache_saved_s": totals[SAVED],
            "cache_retrieval_s": totals[RETRIEVAL],
        },
        "tests": rows,
    }


def markdown(result: dict, header: str, top: int = 40) -> str:
    t = result["totals"]
    lines = [
        "# Where the test suite's time goes: compile events per test (issue 19)",
        "",
        header,
        "",
        f"- {t['tests']} tests; the sum of their wall times {t['wall_s_sum']:.0f} s "
        "(setup + call + teardown, both workers added).",
        f"- In the test processes: XLA backend compile {t['compile_s']:.0f} s of "
        f"{t['programs']} programs, tracing {t['trace_s']:.0f} s, lowering to MLIR "
        f"{t['lower_s']:.0f} s; the shared persistent cache saved {t['cache_saved_s']:.0f} s "
        f"(retrievals {t['cache_retrieval_s']:.1f} s).",
        "",
        f"The {top} tests with most compile + trace + lower time:",
        "",
        "| test | wall (s) | compile (s) | trace (s) | lower (s) | programs | cache saved (s) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for row in result["tests"][:top]:
        wall = "" if row["wall_s"] is None else f"{row['wall_s']:.1f}"
        lines.append(
            f"| {row['test']} | {wall} | {row['compile_s']:.1f} | {row['trace_s']:.1f} | "
            f"{row['lower_s']:.1f} | {row['programs']} | {row['cache_saved_s']:.1f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    args, pytest_args = parser.parse_known_args(argv)
    with tempfile.TemporaryDirectory(prefix="jaxscan-compiles-") as work:
        work = Path(work)
        junit = work / "junit.xml"
        env = dict(os.environ)
        env[EVENTS_VARIABLE] = str(work)
        env["PYTHONPATH"] = os.pathsep.join(
            [str(ROOT / "benchmarks"), *filter(None, [env.get("PYTHONPATH")])]
        )
        load = os.getloadavg()[0]
        stamp = datetime.datetime.now().strftime("%Y-%m-%d %H:%M")
        started = time.perf_counter()
        command = [sys.executable, "-m", "pytest", "-q", "-p", "bench_test_compiles"]
        command += ["-p", "no:cacheprovider", f"--junitxml={junit}", *pytest_args]
        status = subprocess.run(command, cwd=ROOT, env=env).returncode
        wall = time.perf_counter() - started
        result = summarize(work, junit)
    header = (
        f"Started {stamp}, {platform.machine()}, {os.cpu_count()} cores, "
        f"`{' '.join(['pytest', '-q', *pytest_args])}` (exit {status}) in {wall:.0f} s wall, "
        f"load average {load:.1f} at the start. Generated by "
        "`benchmarks/bench_test_compiles.py`."
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result["header"] = header
    (out / "test_compiles.json").write_text(json.dumps(result, indent=1) + "\n")
    (out / "test_compiles.md").write_text(markdown(result, header))
    print(markdown(result, header, top=15))
    return status


if __name__ == "__main__":
    sys.exit(main())

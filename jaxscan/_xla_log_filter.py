"""Known-harmless XLA log lines kept off the `jaxscan` command's stderr.

With the persistent compilation cache on (the commands' default, `jaxscan._cache`), every
program XLA:CPU loads from the cache prints two ~3-KB ERROR lines on CPUs whose LLVM target
has the tuning preferences `+prefer-no-gather` / `+prefer-no-scatter` (e.g. Sapphire Rapids,
Zen 4): cpu_aot_loader.cc compares the features recorded at compile time with the host's ISA
features, and tuning preferences are never among the latter (openxla/xla#44565,
jax-ml/jax#38445). The load goes on and the program runs; measured here, a second
`jaxscan simulate` wrote 133 such lines (226 KB) around its two lines of output.

`install()` routes file descriptor 2 through a filter process that drops exactly those lines
(a mismatch of any other feature, a real ISA difference and a SIGILL risk, is kept) and
passes everything else through unchanged. Why a process and not a thread: it outlives this
one, so what a crash writes on its way down (XLA's check failures, Python's fatal-error
dump) still reaches the terminal; it reads until every writer has closed the pipe, so
output of `os._exit` paths and of child processes is not lost. Python's own `sys.stderr`
keeps writing to the original stderr directly, so progress bars, tracebacks and messages
stay in order with stdout; only output of native code (and of child processes, which
inherit file descriptor 2) takes the detour.

`JAXSCAN_XLA_LOG=all` turns the filter off.
"""

from __future__ import annotations

import atexit
import io
import os
import subprocess
import sys

ENVIRONMENT_VARIABLE = "JAXSCAN_XLA_LOG"

DROPPED = (
    rb"^E\d{4} [0-9:.]+ +\d+ cpu_aot_loader\.cc:\d+\] Loading XLA:CPU AOT result\. "
    rb"Target machine feature \+prefer-no-(?:gather|scatter) is not "
)
"""The dropped lines (a regular expression over bytes, matched at a line's start)."""

WAIT_AT_EXIT_S = 5.0
"""At exit, how long to wait for the filter to pass on what it still holds."""

# The filter process's program. It ignores Ctrl-C (it is also in its own session, out of the
# terminal's process group): the command handles the interrupt and still has to say so.
# A partial line that may be the start of a log line ("E" and a digit) waits for its end;
# any other partial line (a progress bar's carriage return) is passed on at once.
_FILTER = r"""
import os, re, signal
signal.signal(signal.SIGINT, signal.SIG_IGN)
dropped = re.compile(DROPPED)
open_out = [True]
def write(data):
    while data and open_out[0]:
        try:
            data = data[os.write(2, data):]
        except BrokenPipeError:
            open_out[0] = False  # stderr went away: keep reading so no writer blocks
pending = b""
while True:
    chunk = os.read(0, 65536)
    if not chunk:
        break
    pending += chunk
    *lines, pending = pending.split(b"\n")
    out = b"".join(line + b"\n" for line in lines if not dropped.match(line))
    if pending and not (len(pending) < 65536 and re.match(rb"E\d?$|E\d", pending)):
        out, pending = out + pending, b""
    write(out)
write(pending)
"""

_state: dict = {}


def install() -> bool:
    """Route file descriptor 2 through the filter (module docstring); `sys.stderr` is
    re-pointed at the original stderr. Returns whether it was installed: not when
    `JAXSCAN_XLA_LOG=all`, when already installed, or when the filter cannot start (then
    nothing changes)."""
    if os.environ.get(ENVIRONMENT_VARIABLE, "") == "all" or _state:
        return False
    try:
        sys.stderr.flush()
        original = os.dup(2)
        process = subprocess.Popen(
            [sys.executable, "-I", "-S", "-c", f"DROPPED = {DROPPED!r}\n" + _FILTER],
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            stderr=original,
            start_new_session=True,
        )
    except OSError:
        return False
    stream = io.TextIOWrapper(
        io.FileIO(original, "w", closefd=False),
        encoding=sys.stderr.encoding or "utf-8",
        errors=sys.stderr.errors or "backslashreplace",
        line_buffering=True,
        write_through=True,
    )
    os.dup2(process.stdin.fileno(), 2)
    process.stdin.close()
    _state.update(process=process, original=original, stream=stream, previous=sys.stderr)
    sys.stderr = stream
    atexit.register(_close)
    return True


def _close() -> None:
    """At exit: give file descriptor 2 back (the pipe closes once child processes have
    closed it too) and wait for the filter to pass on what it holds."""
    if not _state:
        return
    _state["stream"].flush()
    os.dup2(_state["original"], 2)
    sys.stderr = _state["previous"]
    try:
        _state["process"].wait(timeout=WAIT_AT_EXIT_S)
    except subprocess.TimeoutExpired:
        pass  # a child process still holds the pipe; the filter finishes after it
    _state.clear()

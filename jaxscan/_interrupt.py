"""Ctrl-C of the `jaxscan` command: one line "interrupted" on stderr and exit status 130
(128 + SIGINT), never a traceback, whichever subcommand (or import) it lands in.

`install()` is called first thing when the package is imported by the `jaxscan` console
script (`jaxscan/__init__.py`; importing jax takes seconds, so a Ctrl-C often lands there),
and `run()` wraps each subcommand. Nothing partial is left behind: outputs are written to a
temporary file and renamed (`jaxscan._files`), and the temporary file is removed when the
interrupt unwinds through the write. This module imports nothing from the project.

A Ctrl-C can land where Python does not let an exception through: a garbage-collector
callback (JAX registers one) or a `__del__`, where the KeyboardInterrupt is printed as
"Exception ignored in ..." and dropped. The command then used to run on to the end and exit
0 (seen once in the test suite's real-simulate Ctrl-C test). Inside `run`, such a dropped
interrupt reaches `sys.unraisablehook` (`_redeliver`), which delivers it to the main thread
again, to whatever Python code runs next.
"""

from __future__ import annotations

import _thread
import os
import signal
import sys
import threading
from collections.abc import Callable
from typing import Any

EXIT_STATUS = 130
MESSAGE = "interrupted"

_state: dict[str, Any] = {"interrupted": False}

REDELIVERY_DELAY_S = 0.01
"""Seconds between a dropped interrupt and its redelivery: long enough for the callback
that dropped it to have returned (it runs for microseconds), short for a person."""


def _exit_now(signum: int, frame: Any) -> None:
    """A second Ctrl-C (or one before `run`): say so and leave at once."""
    os.write(2, (MESSAGE + "\n").encode())
    os._exit(EXIT_STATUS)


def _raise(signum: int, frame: Any) -> None:
    """The first Ctrl-C inside `run`: unwind with KeyboardInterrupt (cleanups run), and any
    further one leaves at once."""
    _state["interrupted"] = True
    signal.signal(signal.SIGINT, _exit_now)
    raise KeyboardInterrupt


def _redeliver(unraisable: Any) -> None:
    """`sys.unraisablehook` inside `run`: a KeyboardInterrupt of `_raise` that Python
    dropped (raised in a gc callback or a `__del__`) is delivered again, from a helper
    thread, as a new SIGINT to the main thread's `_raise`; anything else goes to the hook
    that was there before."""
    if isinstance(unraisable.exc_value, KeyboardInterrupt) and _state["interrupted"]:
        signal.signal(signal.SIGINT, _raise)
        _state["redelivery"] = threading.Timer(REDELIVERY_DELAY_S, _thread.interrupt_main)
        _state["redelivery"].start()
        return
    _state["previous_hook"](unraisable)


def install() -> None:
    """From now on a Ctrl-C prints "interrupted" and exits with status 130 at once (used
    while the command's modules are imported, before anything is written)."""
    signal.signal(signal.SIGINT, _exit_now)


def is_console_script() -> bool:
    """Whether this process is the `jaxscan` console script."""
    return bool(sys.argv) and os.path.basename(sys.argv[0]) == "jaxscan"


def run(func: Callable[..., int], *args: Any) -> int:
    """func(*args), its exit status; 130 after printing "interrupted" to stderr when a
    Ctrl-C interrupts it (also when the interrupt surfaces as another exception, e.g.
    re-raised by a library that caught it). Only in the main thread (signals need it)."""
    _state["interrupted"] = False
    _state.pop("redelivery", None)
    previous = signal.signal(signal.SIGINT, _raise)
    _state["previous_hook"] = sys.unraisablehook
    sys.unraisablehook = _redeliver
    try:
        status = func(*args)
    except BaseException:
        if not _state["interrupted"]:
            raise
        return _interrupted()
    finally:
        sys.unraisablehook = _state["previous_hook"]
        if not _state["interrupted"]:
            signal.signal(signal.SIGINT, previous)
    if _state["interrupted"]:
        # A dropped interrupt whose redelivery came too late (func had finished): the
        # command was still asked to stop, so it says so (its outputs are complete). Were
        # the redelivery to fire after all, `_exit_now` says the same and exits 130.
        redelivery = _state.pop("redelivery", None)
        if redelivery is not None:
            redelivery.cancel()
        return _interrupted()
    return status


def _interrupted() -> int:
    """Say "interrupted" and give the exit status; a further Ctrl-C leaves at once."""
    signal.signal(signal.SIGINT, _exit_now)
    print(MESSAGE, file=sys.stderr, flush=True)
    return EXIT_STATUS

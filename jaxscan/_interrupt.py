"""Ctrl-C of the `jaxscan` command: one line "interrupted" on stderr and exit status 130
(128 + SIGINT), never a traceback, whichever subcommand (or import) it lands in.

`install()` is called first thing when the package is imported by the `jaxscan` console
script (`jaxscan/__init__.py`; importing jax takes seconds, so a Ctrl-C often lands there),
and `run()` wraps each subcommand. Nothing partial is left behind: outputs are written to a
temporary file and renamed (`jaxscan._files`), and the temporary file is removed when the
interrupt unwinds through the write. This module imports nothing from the project.
"""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Callable
from typing import Any

EXIT_STATUS = 130
MESSAGE = "interrupted"

_state = {"interrupted": False}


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
    previous = signal.signal(signal.SIGINT, _raise)
    try:
        return func(*args)
    except BaseException:
        if not _state["interrupted"]:
            raise
        signal.signal(signal.SIGINT, _exit_now)
        print(MESSAGE, file=sys.stderr, flush=True)
        return EXIT_STATUS
    finally:
        if not _state["interrupted"]:
            signal.signal(signal.SIGINT, previous)

"""Ctrl-C of the `jaxscan` command (`jaxscan._interrupt`): an interrupt that Python drops
(raised inside a `__del__` or a gc callback) still stops the command. The real command's
Ctrl-C is tested in tests/test_cli.py."""

import signal
import subprocess
import sys
import time

from jaxscan import _interrupt


class _DropsTheInterrupt:
    """Its `__del__` is where the SIGINT handler runs: Python prints and drops what it raises
    there ("Exception ignored in ..."), as it does in JAX's gc callback."""

    def __del__(self):
        _interrupt._raise(signal.SIGINT, None)


def test_an_interrupt_dropped_in_a_finaliser_is_delivered_again(capsys):
    finished = []

    def work():
        _DropsTheInterrupt()  # deleted at once
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            time.sleep(0.001)
        finished.append(True)
        return 0

    before_handler = signal.getsignal(signal.SIGINT)
    before_hook = sys.unraisablehook
    try:
        assert _interrupt.run(work) == _interrupt.EXIT_STATUS
    finally:
        signal.signal(signal.SIGINT, before_handler)
    assert not finished  # stopped within the wait, not run to its end
    err = capsys.readouterr().err
    assert err == "interrupted\n"  # and no "Exception ignored" traceback
    assert sys.unraisablehook is before_hook


def test_other_unraisable_exceptions_go_to_the_previous_hook(capsys):
    seen = []

    class _Fails:
        def __del__(self):
            raise ValueError("in __del__")

    def work():
        _Fails()
        return 0

    before_hook = sys.unraisablehook
    sys.unraisablehook = seen.append
    try:
        assert _interrupt.run(work) == 0
    finally:
        sys.unraisablehook = before_hook
    assert [type(u.exc_value) for u in seen] == [ValueError]


# The module alone (it imports nothing from the project), in its own process: the dropped
# interrupt's redelivery, when the command finishes first, must not reach the caller later.
_FINISHES_FIRST = """
import importlib.util, signal, sys, time
spec = importlib.util.spec_from_file_location("interrupt", sys.argv[1])
interrupt = importlib.util.module_from_spec(spec)
spec.loader.exec_module(interrupt)
class Drops:
    def __del__(self):
        interrupt._raise(signal.SIGINT, None)
def work():
    Drops()
    return 0
status = interrupt.run(work)
time.sleep(0.2)  # past the redelivery's delay
print("status", status)
"""


def test_a_command_that_finishes_before_the_redelivery_still_says_interrupted():
    done = subprocess.run(
        [sys.executable, "-c", _FINISHES_FIRST, _interrupt.__file__],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout == f"status {_interrupt.EXIT_STATUS}\n"
    assert done.stderr == "interrupted\n"

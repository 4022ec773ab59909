"""jaxscan: a differentiable JAX simulator of scanning laser rangefinders and range observers.

Importing the package compiles nothing: submodules are imported here, but every array is
built inside functions, so the first `jit` happens only when a user calls one.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("jaxscan")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0"

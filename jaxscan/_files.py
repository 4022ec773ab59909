"""Atomic output: every file is written to a temporary name beside its target and renamed into
place, so an interrupted or failed run leaves either the old file or the new one, never half."""

from __future__ import annotations

import io
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np


def write_bytes(path: str | Path, data: bytes) -> Path:
    """Write `data` to `path` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(handle, "wb") as file:
            file.write(data)
            file.flush()
            os.fsync(file.fileno())
        # mkstemp creates 0600 files; give outputs the permissions of an ordinary file.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(temporary, 0o666 & ~umask)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return path


def write_text(path: str | Path, text: str) -> Path:
    return write_bytes(path, text.encode())


def write_json(path: str | Path, data: Any) -> Path:
    return write_text(path, json.dumps(data, indent=2, sort_keys=False) + "\n")


def write_npz(path: str | Path, **arrays: Any) -> Path:
    """`numpy.savez_compressed` of `arrays`, written atomically."""
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **{k: np.asarray(v) for k, v in arrays.items()})
    return write_bytes(path, buffer.getvalue())


def figure_bytes(figure, format: str = "png") -> bytes:
    """A matplotlib figure rendered as a file's bytes (dpi 120), and closed (in pyplot, if
    pyplot made it): render every figure first, then write, so that a failure to draw one
    writes nothing."""
    buffer = io.BytesIO()
    figure.savefig(buffer, format=format, dpi=120)
    # A figure made without pyplot (`plotting.error_axes`) has nothing to close; importing
    # pyplot only to close nothing costs about 0.4 s of a command's start.
    pyplot = sys.modules.get("matplotlib.pyplot")
    if pyplot is not None:
        pyplot.close(figure)
    return buffer.getvalue()


def write_figure(path: str | Path, figure) -> Path:
    """Save a matplotlib figure atomically and close it (in pyplot, if pyplot made it)."""
    return write_bytes(path, figure_bytes(figure, Path(path).suffix.lstrip(".") or "png"))

"""Run `poselectr` and freeze it at a chosen point of its file output, for a test to SIGKILL.

A kill at a random time almost never lands inside a write that takes milliseconds, so a test
that only kills at random times can pass while writes are not atomic. This wrapper makes the
moment exact without touching the library: it wraps the file objects Python opens for writing
and, when the chosen point comes, writes the marker file (``KILLPOINT_MARKER``), then sleeps
until the test kills the process from outside. The library's own code runs unchanged up to that
instant (its temporary-file-and-rename logic included), so whatever a real SIGKILL there would
leave on disk, this leaves.

Usage::

    KILLPOINT='{"name": "last.pt", "nth": 3, "after_bytes": 65536}' KILLPOINT_MARKER=/tmp/m \\
        python killpoint.py train --data ... --out ...

``name``: a substring of the base name of the files watched (a temporary file beside
``last.pt`` is named after it, and so is ``last.pt`` itself if someone ever writes it in place).
``nth``: freeze in the nth file opened for writing whose name matches (1-based).
``after_bytes``: freeze once that many bytes went into it (0: at the open itself, before any
byte). The marker holds the path and the byte count where the process froze.
"""

from __future__ import annotations

import builtins
import io
import json
import os
import sys
import time

SPEC = json.loads(os.environ.get("KILLPOINT", "{}"))
MARKER = os.environ.get("KILLPOINT_MARKER", "")
_opened = 0


def _freeze(path: str, written: int) -> None:
    with builtins.open(MARKER + ".tmp", "w") as f:  # the real open: this file is not watched
        json.dump({"path": path, "bytes": written}, f)
    os.replace(MARKER + ".tmp", MARKER)
    while True:  # the test sends SIGKILL; nothing here ever returns
        time.sleep(60)


class _Watched:
    """A writable file that freezes the process after `limit` bytes."""

    def __init__(self, f, path: str, limit: int) -> None:
        self._f, self._path, self._limit, self._written = f, path, limit, 0

    def write(self, data) -> int:
        data = bytes(data) if not isinstance(data, (bytes, str)) else data
        room = self._limit - self._written
        if len(data) >= room:
            if room > 0:
                self._f.write(data[:room])
                self._written += room
            self._f.flush()  # what was written is in the file, as after a real write()
            _freeze(self._path, self._written)
        self._written += len(data)
        return self._f.write(data)

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._f.__exit__(*exc)

    def __iter__(self):
        return iter(self._f)


def _watch(f, path, mode: str):
    global _opened
    name = os.path.basename(str(path))
    if not SPEC or not any(c in mode for c in "wax+") or SPEC["name"] not in name:
        return f
    _opened += 1
    if _opened != SPEC.get("nth", 1):
        return f
    limit = int(SPEC.get("after_bytes", 0))
    if limit <= 0:
        f.flush()
        _freeze(str(path), 0)
    return _Watched(f, str(path), limit)


_real_open, _real_fdopen = builtins.open, os.fdopen


def _open(file, mode="r", *args, **kwargs):
    return _watch(_real_open(file, mode, *args, **kwargs), file, mode)


def _fdopen(fd, mode="r", *args, **kwargs):
    f = _real_fdopen(fd, mode, *args, **kwargs)
    # os.fdopen has no path: name the file by its descriptor's link (Linux /proc)
    try:
        path = os.readlink(f"/proc/self/fd/{fd}")
    except OSError:
        path = str(fd)
    return _watch(f, path, mode)


builtins.open = io.open = _open  # pathlib's Path.open calls io.open
os.fdopen = _fdopen

if __name__ == "__main__":
    from poselectr.cli import main

    sys.exit(main(sys.argv[1:]))

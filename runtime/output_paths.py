"""Output paths checked before the work that fills them, and text files written atomically.

A command that runs for minutes (an export, a calibration, an evaluation) and only then finds it
cannot write its result has lost that work: every command checks its output paths first, with
these, and names the flag in the message.
"""

from __future__ import annotations

import os
from pathlib import Path

from runtime.errors import PoselectrError
from runtime.model_file import atomic_write_bytes


def _nearest_existing(path: Path) -> Path:
    path = path.absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def check_output_file(path: str | Path, flag: str, suffixes: tuple[str, ...] = ()) -> Path:
    """`path` as a file a command may write (its missing folders are created when written).

    Args:
        path: the file to be written.
        flag: the command-line flag that named it, for the message (`--out`).
        suffixes: the allowed suffixes, lower case with the dot (`(".png", ".jpg")`); empty: any.

    Raises:
        PoselectrError: `path` is a folder, has another suffix, or lies under a file or a folder
            this user cannot write.
    """
    p = Path(path)
    example = p / f"out{suffixes[0] if suffixes else ''}"
    if p.is_dir():
        raise PoselectrError(f"{flag} {p} is a folder; give a file path such as {example}")
    if suffixes and p.suffix.lower() not in suffixes:
        raise PoselectrError(f"{flag} {p}: give a file name ending in {' or '.join(suffixes)}")
    _check_writable_folder(p.parent, flag, p)
    return p


def check_output_folder(path: str | Path, flag: str) -> Path:
    """`path` as a folder a command may create or write into.

    Raises:
        PoselectrError: `path` is a file, or lies under a file or a folder this user cannot write.
    """
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise PoselectrError(f"{flag} {p} is a file; give a folder (it is created if missing)")
    _check_writable_folder(p, flag, p)
    return p


def _check_writable_folder(folder: Path, flag: str, named: Path) -> None:
    anchor = _nearest_existing(folder)
    if not anchor.is_dir():
        raise PoselectrError(f"{flag} {named}: {anchor} is a file, so no folder can be made there")
    if not os.access(anchor, os.W_OK | os.X_OK):
        raise PoselectrError(f"{flag} {named}: no permission to write in {anchor}; pick another path")


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write UTF-8 `text` to `path` atomically (the old file or the new one, never half of one)."""
    atomic_write_bytes(Path(path), lambda f: f.write(text.encode("utf-8")))

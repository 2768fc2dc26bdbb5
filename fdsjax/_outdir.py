"""Write an output folder as a whole or not at all."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path


class OutputDirError(ValueError):
    """The output folder cannot be written (exists and is not empty, not a folder, ...)."""


def check_output_dir(path: str | Path, *, force: bool = False) -> Path:
    """Fail early (before any work) when `path` cannot receive a fresh output."""
    p = Path(path)
    if p.exists():
        if not p.is_dir():
            raise OutputDirError(f"--out {p}: exists and is not a folder")
        if any(p.iterdir()) and not force:
            raise OutputDirError(f"--out {p}: folder exists and is not empty (use --force to replace it)")
    parent = p.absolute().parent
    if not parent.exists():
        raise OutputDirError(f"--out {p}: parent folder {parent} does not exist")
    return p


@contextlib.contextmanager
def atomic_output_dir(path: str | Path, *, force: bool = False):
    """Yield a temporary folder beside `path`; on success it replaces `path` in one rename.

    On an exception (or an interrupt) the temporary folder is removed and `path` is left
    as it was: no half-written output ever appears under its final name.
    """
    final = check_output_dir(path, force=force)
    parent = final.absolute().parent
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=parent))
    try:
        yield tmp
        old = None
        if final.exists():
            old = parent / f".{final.name}.old-{os.getpid()}"
            os.rename(final, old)
        os.rename(tmp, final)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise

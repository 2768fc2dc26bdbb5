"""Write an output folder as a whole or not at all."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path


class OutputDirError(ValueError):
    """The output folder cannot be written (exists and is not empty, not a folder, ...)."""


def _missing_parents(p: Path) -> list[Path]:
    """The ancestors of `p` that do not exist yet, outermost first."""
    missing = []
    parent = p.absolute().parent
    while not parent.exists():
        missing.append(parent)
        parent = parent.parent
    return missing[::-1]


def check_output_dir(path: str | Path, *, force: bool = False) -> Path:
    """Fail early (before any work) when `path` cannot receive a fresh output.

    Missing parent folders are fine (they are created when the output is written), as
    long as the nearest existing ancestor is a folder.
    """
    p = Path(path)
    if p.exists():
        if not p.is_dir():
            raise OutputDirError(f"--out {p}: exists and is not a folder")
        if any(p.iterdir()) and not force:
            raise OutputDirError(f"--out {p}: folder exists and is not empty (use --force to replace it)")
    missing = _missing_parents(p)
    anchor = (missing[0] if missing else p.absolute()).parent
    if not anchor.is_dir():
        raise OutputDirError(f"--out {p}: {anchor} exists and is not a folder")
    if not os.access(anchor, os.W_OK | os.X_OK):
        raise OutputDirError(f"--out {p}: folder {anchor} is not writable")
    return p


@contextlib.contextmanager
def atomic_output_dir(path: str | Path, *, force: bool = False):
    """Yield a temporary folder beside `path`; on success it replaces `path` in one rename.

    Missing parent folders are created first (``--out out/demo`` on a fresh clone). On an
    exception (or an interrupt) the temporary folder and the parents created here are
    removed and `path` is left as it was (when the old folder had already been moved aside and
    the new one fails to move in, the old one is moved back): no half-written output ever
    appears under its final name.
    """
    final = check_output_dir(path, force=force)
    created = _missing_parents(final)
    parent = final.absolute().parent
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=parent))
    old = None
    try:
        yield tmp
        if final.exists():
            old = parent / f".{final.name}.old-{os.getpid()}"
            os.rename(final, old)
        os.rename(tmp, final)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        if old is not None and not final.exists():
            os.rename(old, final)  # the new folder did not move in: put the old one back
        shutil.rmtree(tmp, ignore_errors=True)
        for d in reversed(created):
            with contextlib.suppress(OSError):
                d.rmdir()  # only if still empty
        raise

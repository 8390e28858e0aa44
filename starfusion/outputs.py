"""Output files that never replace an input and appear under their name only when complete.

A command writes to ``NAME.partial.EXT`` beside the output and renames it to
``NAME.EXT`` when it is done (``os.replace``: atomic on one file system, so a
reader sees the old file or the new one, never half of either). A run that
is interrupted or killed leaves the partial file under its ``.partial``
name: its data are kept (flight logs written so far read back, truncated or
not) and an earlier complete output of the same name is untouched.

An output path that is one of the command's inputs is refused before
anything is opened, by file identity (``os.path.samefile``: the same file
through a symlink, a hard link or another spelling of the path) as well as
by name.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable

from starfusion.errors import InputError

PARTIAL_TAG = ".partial"


def partial_path(path: str | os.PathLike) -> Path:
    """Where the output is written until it is complete: ``out/fused.mcap`` -> ``out/fused.partial.mcap``."""
    p = Path(path)
    return p.with_name(f"{p.stem}{PARTIAL_TAG}{p.suffix}")


def same_file(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """True when both paths name one file (identity where both exist, else the resolved path)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return Path(a).resolve() == Path(b).resolve()


class DurableOutput:
    """One output file of a command: written at ``partial``, renamed into place by ``commit()``.

    inputs: every file the command reads; the output (and its partial name)
    may be none of them. option: how the command line names the output, for
    the error message.
    """

    def __init__(self, path: str | os.PathLike, *, inputs: Iterable[str | os.PathLike] = (), option: str = "-o"):
        self.path = Path(path)
        self.partial = partial_path(self.path)
        for source in inputs:
            if source is None:
                continue
            for candidate in (self.path, self.partial):
                if same_file(candidate, source):
                    raise InputError(
                        f"{option} {path} would overwrite the input {source}"
                        + ("" if candidate == self.path else f" (the output is written as {candidate} first)")
                        + ": pass an output path that is not one of the inputs"
                    )
        if self.path.is_dir():
            raise InputError(f"{option} {path} is a folder: pass a file path inside it")
        folder = self.path.parent
        if not folder.is_dir() or not os.access(folder, os.W_OK):
            raise InputError(f"{option} {path}: the folder {folder} does not exist or is not writable; "
                             "pass a path in an existing, writable folder")
        self.committed = False

    def commit(self) -> Path:
        """Flush the finished partial file to disk and rename it to the output's name."""
        with open(self.partial, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(self.partial, self.path)
        try:  # the rename itself survives a power cut only once the folder is synced
            fd = os.open(self.path.parent, os.O_RDONLY)
        except OSError:
            fd = None
        if fd is not None:
            try:
                os.fsync(fd)
            except OSError:
                pass
            finally:
                os.close(fd)
        self.committed = True
        return self.path

    def discard(self) -> None:
        """Remove the partial file (a run that failed before writing anything worth keeping)."""
        self.partial.unlink(missing_ok=True)


__all__ = ["DurableOutput", "PARTIAL_TAG", "partial_path", "same_file"]

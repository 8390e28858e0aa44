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
by name; so is a file inside an input folder (a rosbag2 bag).

``format="ros2"``: the output is a rosbag2 folder ``NAME/`` (``NAME_0.mcap``
and ``metadata.yaml``), written as ``NAME.partial/`` and renamed the same
way; an input inside either folder is refused, and an existing folder is
replaced only if it holds nothing but a bag (``metadata.yaml``, ``*.mcap``).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Iterable

from starfusion.errors import InputError

PARTIAL_TAG = ".partial"
OUTPUT_FORMATS = ("mcap", "ros2")  # one MCAP file, or a rosbag2 folder holding it
_BAG_FILES = ("metadata.yaml", "metadata.yaml.tmp")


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


def _is_bag_folder(path: Path) -> bool:
    """A folder holding nothing but a rosbag2 bag's files (or nothing): safe to replace."""
    return path.is_dir() and all(
        e.is_file() and not e.is_symlink() and (e.name in _BAG_FILES or e.suffix == ".mcap") for e in path.iterdir())


def _inside(path: Path, folder: Path) -> bool:
    try:
        return path.resolve().is_relative_to(folder.resolve())
    except OSError:
        return False


class DurableOutput:
    """One output of a command: written at ``partial``, renamed into place by ``commit()``.

    inputs: every file (or rosbag2 folder) the command reads; the output (and
    its partial name) may be none of them nor a file inside one. option: how
    the command line names the output, for the error message. format:
    "mcap" (a file) or "ros2" (a rosbag2 folder; ``prepare()`` makes the
    partial folder and returns the MCAP file to write in it).
    """

    def __init__(self, path: str | os.PathLike, *, inputs: Iterable[str | os.PathLike] = (), option: str = "-o",
                 format: str = "mcap"):
        if format not in OUTPUT_FORMATS:
            raise InputError(f"output format {format!r}: pass one of {', '.join(OUTPUT_FORMATS)}")
        self.format = format
        self.path = Path(path)
        self.partial = partial_path(self.path)
        for source in inputs:
            if source is None:
                continue
            inside_source = sorted(Path(source).iterdir()) if Path(source).is_dir() else []
            for candidate in (self.path, self.partial):
                if same_file(candidate, source) or any(same_file(candidate, f) for f in inside_source):
                    raise InputError(
                        f"{option} {path} would overwrite the input {source}"
                        + ("" if candidate == self.path else f" (the output is written as {candidate} first)")
                        + ": pass an output path that is not one of the inputs"
                    )
                if format == "ros2" and _inside(Path(source), candidate):
                    raise InputError(f"{option} {path}: the input {source} is inside the output folder {candidate}, "
                                     "which is replaced: pass an output folder that holds no input")
        if format == "mcap" and self.path.is_dir():
            raise InputError(f"{option} {path} is a folder: pass a file path inside it (or --format ros2 for a rosbag2 folder)")
        if format == "ros2":
            for folder in (self.path, self.partial):
                if folder.exists() and not folder.is_dir():
                    raise InputError(f"{option} {path}: {folder} is a file; --format ros2 writes a folder: pass a folder path")
                if folder.is_dir() and not _is_bag_folder(folder):
                    raise InputError(f"{option} {path}: the folder {folder} holds other files than a rosbag2 bag "
                                     "(metadata.yaml, *.mcap) and would be replaced: pass a new folder path")
        folder = self.path.parent
        if not folder.is_dir() or not os.access(folder, os.W_OK):
            raise InputError(f"{option} {path}: the folder {folder} does not exist or is not writable; "
                             "pass a path in an existing, writable folder")
        self.committed = False

    @property
    def target(self) -> Path:
        """The MCAP file the command writes: ``partial``, or ``partial/NAME_0.mcap`` for a rosbag2 folder."""
        return self.partial if self.format == "mcap" else self.partial / f"{self.path.name}_0.mcap"

    def prepare(self) -> Path:
        """Ready the partial output (a rosbag2 folder: made, emptied of an interrupted run's files); returns ``target``."""
        if self.format == "ros2":
            if self.partial.is_dir() and _is_bag_folder(self.partial):
                shutil.rmtree(self.partial)
            self.partial.mkdir()
        return self.target

    def seal(self) -> None:
        """A rosbag2 partial folder whose MCAP is finished (an interrupted run) gets its metadata.yaml; best effort."""
        if self.format == "ros2" and self.target.is_file():
            from starfusion.flightlog.rosbag2_out import write_bag_metadata

            try:
                write_bag_metadata(self.partial, self.target.name)
            except (InputError, OSError, ValueError):
                pass  # an unfinished MCAP: the folder still holds it, readable by starfusion

    def commit(self) -> Path:
        """Flush the finished partial output to disk and rename it to the output's name."""
        if self.format == "ros2":
            return self._commit_folder()
        with open(self.partial, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(self.partial, self.path)
        self._sync_parent()
        self.committed = True
        return self.path

    def _commit_folder(self) -> Path:
        from starfusion.flightlog.rosbag2_out import write_bag_metadata

        write_bag_metadata(self.partial, self.target.name)
        with open(self.target, "rb+") as f:
            os.fsync(f.fileno())
        _fsync_dir(self.partial)
        old = None
        if self.path.is_dir():  # a bag written before (checked when the output was made): out of the way, then removed
            if not _is_bag_folder(self.path):
                raise InputError(f"{self.path} holds other files than a rosbag2 bag now: not replaced; the output is "
                                 f"in {self.partial}")
            old = self.path.with_name(f".{self.path.name}.replaced-{os.getpid()}")
            os.replace(self.path, old)
        os.replace(self.partial, self.path)
        self._sync_parent()
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        self.committed = True
        return self.path

    def _sync_parent(self) -> None:
        _fsync_dir(self.path.parent)

    def discard(self) -> None:
        """Remove the partial output (a run that failed before writing anything worth keeping)."""
        if self.format == "ros2":
            if self.partial.is_dir() and _is_bag_folder(self.partial):
                shutil.rmtree(self.partial)
            return
        self.partial.unlink(missing_ok=True)


def _fsync_dir(folder: Path) -> None:
    """A rename (or new entry) survives a power cut only once its folder is synced; best effort."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


__all__ = ["DurableOutput", "OUTPUT_FORMATS", "PARTIAL_TAG", "partial_path", "same_file"]

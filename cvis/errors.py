"""The one error type the CLI turns into ``error: ...`` and a non-zero exit."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


class CliError(Exception):
    """A user-facing error: bad arguments, unreadable or invalid input. The message says what and where."""

    def __init__(self, message: str, exit_code: int = 2) -> None:
        super().__init__(message)
        self.exit_code = exit_code


def describe_validation_error(exc: Exception) -> str:
    """One line per problem of a pydantic ``ValidationError`` (``field.path: message``); else ``str(exc)``."""
    errors = getattr(exc, "errors", None)
    if not callable(errors):
        return str(exc)
    lines = []
    for err in errors():
        loc = ".".join(str(p) for p in err.get("loc", ())) or "(root)"
        msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
        lines.append(f"{loc}: {msg}")
    return "; ".join(lines)


def check_output_file(path: Path, option: str) -> None:
    """Before a long run: ``path`` can be written as a file (not a directory; its nearest existing parent is a
    writable directory), else a :class:`CliError` naming ``option``. Nothing is created."""
    if path.is_dir():
        raise CliError(f"{option} {path}: is a directory (give a file name)")
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise CliError(f"{option} {path}: {parent} is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise CliError(f"{option} {path}: cannot write in {parent}")


def check_output_dir(path: Path, option: str) -> None:
    """Before any work: ``path`` is a directory files can be written in, or one that can be created, else a
    :class:`CliError` naming ``option``. Tried for real (a temporary file in it, or the missing directories made
    and removed again: permissions alone do not tell, e.g. under ``/proc`` as root); nothing is left behind."""
    if path.exists():
        if not path.is_dir():
            raise CliError(f"{option} {path}: exists and is not a directory")
        try:
            with tempfile.TemporaryFile(dir=path):
                pass
        except OSError as exc:
            raise CliError(f"{option} {path}: cannot write in it: {exc.strerror or exc}") from None
        return
    missing = [path]
    while not missing[-1].parent.exists() and missing[-1].parent != missing[-1]:
        missing.append(missing[-1].parent)
    if not missing[-1].parent.is_dir():
        raise CliError(f"{option} {path}: {missing[-1].parent} is not a directory")
    made: list[Path] = []
    try:
        for directory in reversed(missing):
            directory.mkdir()
            made.append(directory)
    except OSError as exc:
        raise CliError(f"{option} {path}: cannot create the directory: {exc.strerror or exc}") from None
    finally:
        for directory in reversed(made):
            directory.rmdir()

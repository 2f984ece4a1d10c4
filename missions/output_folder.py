"""The folder a flight (or a companion, or a campaign) writes its logs to: created and probed before anything flies.

:func:`prepare_output_folder` creates the folder (and its parents) and writes and removes a probe file
in it, so that a file where the folder should be, a parent that is a file, or a folder that cannot be
written (read-only, no permission, a full disk) is one line before the flight, not a traceback after it.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


class OutputFolderError(OSError):
    """An output folder that cannot be created or written; the message names the option and the folder."""


def prepare_output_folder(path: str | os.PathLike, option: str = "--out") -> Path:
    """Create ``path`` (parents too) and check that a file can be written in it; return it as a Path.

    Raises :class:`OutputFolderError` ``"{option} {path}: ..."`` naming the problem.
    """
    folder = Path(path)
    label = f"{option} {folder}"
    if folder.exists() and not folder.is_dir():
        raise OutputFolderError(f"{label}: is a file, not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        blocker = next((p for p in folder.parents if p.exists() and not p.is_dir()), None)
        where = f" ({blocker} is a file)" if blocker is not None else ""
        raise OutputFolderError(f"{label}: cannot create the folder{where}") from None
    except OSError as exc:
        raise OutputFolderError(f"{label}: cannot create the folder ({exc.strerror or exc})") from None
    try:
        with tempfile.TemporaryFile(dir=folder, prefix=".write-probe-"):
            pass
    except OSError as exc:
        raise OutputFolderError(f"{label}: cannot write in the folder ({exc.strerror or exc})") from None
    return folder

"""Whether a cache folder can be trusted with what it holds, by the rule ssh applies to its keys.

Both caches keep programs that a later run executes: JAX's persistent compilation cache holds
compiled executables (machine code), the program store lowered programs. Whoever can write in
the folder, or in a folder above it, can therefore run code in every process that reads it.
A folder is trusted when it and every folder above it (as written, and with symbolic links
resolved) is owned by this user or by root and is writable by no one else. Above the folder
itself, a folder others can write to is accepted when it has the sticky bit (``/tmp``): others
can then neither rename nor remove what is ours in it.

Folders are created with permissions 0700 and files written here get 0600.
"""

from __future__ import annotations

import os
import stat
import warnings
from pathlib import Path

FOLDER_MODE = 0o700
FILE_MODE = 0o600
# Write permission for the group or for other users.
_OTHERS_WRITE = stat.S_IWGRP | stat.S_IWOTH


class UntrustedFolderWarning(UserWarning):
    """A cache folder others can write to was not used."""


def stat_problem(info: os.stat_result, uid: int, *, ancestor: bool) -> str | None:
    """Why a folder with this ``os.lstat`` result cannot be trusted by user ``uid`` (None: it
    can). ``ancestor``: the folder lies above the one in question, where a sticky folder that
    others can write to (``/tmp``) is accepted."""
    if info.st_uid not in (uid, 0):
        return f"it is owned by user {info.st_uid}"
    if info.st_mode & _OTHERS_WRITE and not (ancestor and info.st_mode & stat.S_ISVTX):
        return f"others can write to it (permissions {stat.S_IMODE(info.st_mode):o})"
    return None


def _chains(folder: Path) -> list[Path]:
    """The folder and every folder above it, as written (made absolute) and resolved."""
    written = Path(os.path.abspath(folder))
    resolved = written.resolve()
    seen: list[Path] = []
    for start in (written, resolved):
        for path in (start, *start.parents):
            if path not in seen:
                seen.append(path)
    return seen


def untrusted_reason(folder: Path | str) -> str | None:
    """Why ``folder`` (which exists) cannot be trusted, naming the folder at fault; None when
    it can. Always None where there are no user ids (Windows)."""
    if not hasattr(os, "geteuid"):
        return None
    folder = Path(folder)
    uid = os.geteuid()
    own = {Path(os.path.abspath(folder)), Path(os.path.abspath(folder)).resolve()}
    for path in _chains(folder):
        try:
            info = os.lstat(path)
        except OSError as error:
            return f"{path} cannot be examined ({error.strerror})"
        if stat.S_ISLNK(info.st_mode):
            continue  # a link's own permissions mean nothing; its folder's are checked
        problem = stat_problem(info, uid, ancestor=path not in own)
        if problem is not None:
            return f"{path}: {problem}"
    return None


def make_private_folder(folder: Path | str) -> str | None:
    """Create ``folder`` and the folders missing above it with permissions 0700; then return
    why it cannot be trusted (None: it can). Raises OSError when it cannot be created."""
    folder = Path(os.path.abspath(folder))
    missing = [path for path in (folder, *folder.parents) if not path.exists()]
    for path in reversed(missing):
        try:
            path.mkdir(mode=FOLDER_MODE)
        except FileExistsError:  # made by another process meanwhile
            pass
    return untrusted_reason(folder)


def read_private_file(path: Path | str) -> bytes:
    """The bytes of ``path``, a regular file (not a link) that this user owns and no one else
    can write to; OSError otherwise."""
    # not following a link, nor waiting on a pipe put in the file's place
    flags = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0)
    handle = os.open(path, flags)
    try:
        info = os.fstat(handle)
        if not stat.S_ISREG(info.st_mode):
            raise OSError(f"{path} is not a regular file")
        if hasattr(os, "geteuid") and (info.st_uid != os.geteuid() or info.st_mode & _OTHERS_WRITE):
            raise OSError(f"{path} is not this user's own file")
    except OSError:
        os.close(handle)
        raise
    with os.fdopen(handle, "rb") as file:
        return file.read()


def warn_untrusted(folder: Path | str, reason: str, what: str) -> None:
    """One line: ``what`` in ``folder`` is not used, and why."""
    warnings.warn(
        f"lvmarl: not using {what} in {folder}: {reason}; anyone who can write there could "
        "run code in this process (make it yours alone, chmod go-w, or choose another "
        "compile_cache=FOLDER)",
        UntrustedFolderWarning,
        stacklevel=3,
    )

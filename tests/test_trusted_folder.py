"""trusted_folder.py: which folders and files a cache may use (the rule ssh applies to its
keys), and the modes of what it creates."""

from __future__ import annotations

import os
import stat

import pytest

from lvmarl.runs import trusted_folder
from lvmarl.runs.trusted_folder import read_private_file, stat_problem, untrusted_reason

ME = 1000


def info(mode: int, uid: int = ME) -> os.stat_result:
    """An ``os.lstat`` result with this mode (type bits included) and owner."""
    return os.stat_result((mode, 0, 0, 1, uid, 0, 0, 0, 0, 0))


@pytest.mark.parametrize(
    ("mode", "uid", "ancestor", "problem"),
    [
        (0o40700, ME, False, None),
        (0o40755, ME, False, None),
        (0o40755, 0, False, None),  # root's folders are trusted, as ssh trusts them
        (0o40755, 1001, False, "it is owned by user 1001"),
        (0o40775, ME, False, "others can write to it (permissions 775)"),
        (0o40757, ME, True, "others can write to it (permissions 757)"),
        (0o41777, 0, True, None),  # /tmp, above the folder
        (0o41777, 0, False, "others can write to it (permissions 1777)"),  # the folder itself
    ],
)
def test_stat_problem(mode, uid, ancestor, problem):
    assert stat_problem(info(mode, uid), ME, ancestor=ancestor) == problem


def test_a_private_folder_is_trusted(tmp_path):
    folder = tmp_path / "x" / "y"
    assert trusted_folder.make_private_folder(folder) is None
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    assert untrusted_reason(folder) is None


def test_a_folder_owned_by_another_user_is_named(tmp_path, monkeypatch):
    folder = tmp_path / "theirs"
    folder.mkdir(mode=0o755)
    if os.geteuid() == 0:  # root can give the folder away
        owner = 4242
        os.chown(folder, owner, -1)
    else:  # others pretend to be another user
        owner = os.geteuid()
        monkeypatch.setattr(os, "geteuid", lambda: owner + 1)
    assert untrusted_reason(folder) == f"{folder}: it is owned by user {owner}"


def test_only_this_users_own_regular_files_are_read(tmp_path):
    mine = tmp_path / "entry"
    mine.write_bytes(b"data")
    mine.chmod(0o600)
    assert read_private_file(mine) == b"data"
    mine.chmod(0o620)
    with pytest.raises(OSError, match="not this user's own file"):
        read_private_file(mine)
    mine.chmod(0o600)
    link = tmp_path / "link"
    link.symlink_to(mine)
    with pytest.raises(OSError):
        read_private_file(link)
    with pytest.raises(OSError, match="not a regular file"):
        read_private_file(tmp_path)

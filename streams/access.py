"""Who may use a segment: file modes, the bench's group, the owner check, and reserved space.

Segments, parameter and status blocks and reader semaphores are created ``0600`` (owner only)
unless a group is configured (``configure(group)``, the conf's ``loop.shm_group``, or the
environment variable ``PLWFS_SHM_GROUP``): they are then ``0660`` and owned by that group, so
the users of a multi-user bench who share it can read and write them. The mode is set with
``fchmod`` after creation, so the umask does not change it.

Opening checks the owner: a segment must belong to this user (effective uid), or, with a group
configured, to that group with no access for others. A segment another user put there first is
refused with an error naming its owner, rather than trusted.

Every file is created new (``O_CREAT | O_EXCL | O_NOFOLLOW``, so a planted file or symlink is
never followed or reused) and its space reserved at once (``posix_fallocate``), so a full
``/dev/shm`` is an error at creation naming the bytes needed and free, not a SIGBUS mid-run.
"""

from __future__ import annotations

import grp
import os
import pwd
import stat

from .errors import StreamError

__all__ = ["MODE_PRIVATE", "MODE_GROUP", "OPEN_NEW_FLAGS", "OPEN_FLAGS", "StreamPermissionError",
           "configure", "group_id", "mode", "create_new", "open_existing", "check_owner", "reserve",
           "share_semaphore"]

MODE_PRIVATE = 0o600  # owner read/write: the default for segments, blocks and semaphores
MODE_GROUP = 0o660    # with a configured group: the group reads and writes too
OPEN_NEW_FLAGS = os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC
OPEN_FLAGS = os.O_RDWR | os.O_NOFOLLOW | os.O_CLOEXEC
SEM_DIR = "/dev/shm"  # where glibc keeps named semaphores (sem.NAME)


class StreamPermissionError(StreamError, PermissionError):
    """A segment (or block) belongs to someone this process must not trust, or cannot be shared."""


_gid: int | None = None


def _resolve(group) -> int | None:
    if group is None or group == "":
        return None
    if isinstance(group, int) and not isinstance(group, bool):
        return group
    try:
        return grp.getgrnam(str(group)).gr_gid
    except KeyError:
        raise StreamPermissionError(f"shared-memory group {group!r} does not exist on this machine "
                                    "(loop.shm_group / PLWFS_SHM_GROUP); create it or leave it empty") from None


def configure(group=None) -> None:
    """Use ``group`` (a name or gid; None or "" for none) for every file this process creates from now.

    With a group, files are created ``0660`` and owned by it, and files of that group are accepted
    on open whoever created them; without, files are ``0600`` and must belong to this user.
    """
    global _gid
    _gid = _resolve(group)


def group_id() -> int | None:
    """The configured group's gid, or None."""
    return _gid


def mode() -> int:
    """The mode new files get: MODE_GROUP with a configured group, else MODE_PRIVATE."""
    return MODE_PRIVATE if _gid is None else MODE_GROUP


def _share(fd: int) -> None:
    os.fchmod(fd, mode())
    if _gid is not None:
        os.fchown(fd, -1, _gid)


def create_new(path: str) -> int:
    """Create ``path`` (it must not exist, and is never a symlink followed); return its fd, mode set.

    Raises FileExistsError if something is already there.
    """
    fd = os.open(path, OPEN_NEW_FLAGS, MODE_PRIVATE)
    try:
        _share(fd)
    except BaseException:
        os.close(fd)
        os.unlink(path)
        raise
    return fd


def _user(uid: int) -> str:
    try:
        return f"{pwd.getpwuid(uid).pw_name} (uid {uid})"
    except KeyError:
        return f"uid {uid}"


def check_owner(fd: int, path: str) -> os.stat_result:
    """Refuse the open file ``fd`` (at ``path``) unless this user, or the configured group, owns it."""
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        raise StreamPermissionError(f"{path} is not a regular file; refusing to map it")
    if st.st_uid == os.geteuid():
        return st
    if _gid is not None and st.st_gid == _gid and not st.st_mode & 0o007:
        return st
    shared = "" if _gid is None else f" and is not of the shared group (gid {_gid}) with no access for others"
    raise StreamPermissionError(
        f"{path} belongs to {_user(st.st_uid)}, not to this user ({_user(os.geteuid())}){shared}; "
        "refusing to use a segment someone else created: remove it, or set loop.shm_group "
        "(PLWFS_SHM_GROUP) to a group both users share")


def open_existing(path: str) -> int:
    """Open an existing segment read-write (no symlink followed) and check its owner; return the fd.

    Raises FileNotFoundError if there is none.
    """
    fd = os.open(path, OPEN_FLAGS)
    try:
        check_owner(fd, path)
    except BaseException:
        os.close(fd)
        raise
    return fd


def reserve(fd: int, size: int, path: str, what: str) -> None:
    """Allocate ``size`` bytes of ``fd`` now (posix_fallocate): a full tmpfs fails here, clearly."""
    try:
        os.posix_fallocate(fd, 0, size)
    except OSError as exc:
        where = os.path.dirname(path) or "."
        try:
            sv = os.statvfs(where)
            free = f"{sv.f_bavail * sv.f_frsize} bytes free of {sv.f_blocks * sv.f_frsize}"
        except OSError:
            free = "free space unknown"
        raise StreamError(f"{what}: cannot reserve {size} bytes in {where} ({free}): "
                          f"{exc.strerror}; free some space (python -m streams rm --stale) or "
                          f"enlarge {where}") from None


def share_semaphore(name: str) -> None:
    """Give the named semaphore ``name`` (with its leading '/') the mode and group of new files.

    sem_open applies the umask to the mode it is given; this sets it exactly, as for segments.
    """
    path = os.path.join(SEM_DIR, "sem." + name.lstrip("/"))
    fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
    try:
        _share(fd)
    finally:
        os.close(fd)


configure(os.environ.get("PLWFS_SHM_GROUP") or None)

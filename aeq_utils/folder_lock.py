"""The locks that keep one writer in a folder: flock on a lock file (released with its process, however it ends),
opened with one-line errors, and handed from a sweep's job to the script it starts (LOCK_FD)."""
import contextlib
import fcntl
import os
import socket

from aeq_utils.errors import EXIT_BUSY, UsageError

LOCK_FD = "AEQ_RUN_LOCK_FD"  # a sweep's job hands its lock on the folder to the script it starts by this variable


def open_lock(path, mode="a+"):
    """The lock file at `path`, opened (made if missing); a path that is no file, or one this user may not open,
    is a UsageError naming it."""
    try:
        return open(path, mode)
    except IsADirectoryError:
        raise UsageError(f"the lock file {path} is a folder: remove it (it holds nothing a run needs)") from None
    except OSError as e:  # PermissionError, a dangling link into a missing folder
        raise UsageError(f"cannot open the lock file {path} ({e.strerror}): make it writable or remove it") from None


def try_lock(f, path):
    """flock(f), exclusive, not waiting: True, or False when another process holds it. A filesystem without file
    locks stops the program: nothing would keep two writers apart."""
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False
    except OSError as e:  # Lustre mounted without -o flock, say
        raise UsageError(f"cannot lock {path} ({e.strerror}): run from a folder whose filesystem has file locks "
                         "(flock; Lustre: mounted with -o flock)") from None


def inherited_lock(path):
    """The lock on `path` that a sweep's job holds and handed to this process (LOCK_FD), or None."""
    with contextlib.suppress(KeyError, ValueError, OSError):
        fd = int(os.environ[LOCK_FD])
        if os.path.samestat(os.fstat(fd), os.stat(path)):
            return os.fdopen(fd, "a+")
    return None


def hold(path, folder):
    """Locks `folder` by its lock file `path` for this process (or takes over its job's lock): the open lock
    file, to close when done. A folder another process holds is a UsageError of exit 73 naming the holder."""
    f = inherited_lock(path) or open_lock(path)
    try:
        locked = try_lock(f, path)
        f.seek(0)
        holder = f.read().strip()
        if not locked:
            raise UsageError(f"{folder} is being written by {holder or 'another process'} (it holds {path}): "
                             "wait until it ends, or stop it, then run this again", EXIT_BUSY)
        f.truncate(0)
        f.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
        f.flush()
        return f
    except BaseException:
        f.close()
        raise

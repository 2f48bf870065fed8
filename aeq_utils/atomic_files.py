"""Writing a run's files so that a kill at any instant leaves each one whole: atomic replacement, JSON, and CSVs
appended a row at a time (a row cut short by a kill is dropped when read); a full disk is a DiskFull."""
import contextlib
import csv
import errno
import io
import json
import os
import shutil
from pathlib import Path

from aeq_utils.errors import DiskFull, RunFileError

NO_SPACE = (errno.ENOSPC, errno.EDQUOT)  # the errnos of a full disk or quota


def out_of_space(e):
    """Whether a full disk caused `e`: torch.save reports one as a RuntimeError ("unexpected pos") raised while
    handling the write's ENOSPC."""
    while e is not None:
        if isinstance(e, OSError) and e.errno in NO_SPACE:
            return True
        e = e.__cause__ or e.__context__
    return False


def disk_full(e):
    """The DiskFull of an OSError of a full disk (its file's folder named), or None for any other OSError."""
    if e.errno not in NO_SPACE:
        return None
    where = os.path.dirname(os.path.abspath(e.filename)) if e.filename else os.getcwd()
    return DiskFull(where, shutil.disk_usage(where).free)


def write_atomically(path, write, size=0):
    """write(f) into a temporary file, fsync, rename over `path`: a kill at any instant leaves the old file whole.
    If the disk fills up, the temporary file is removed and DiskFull says how much `size` (bytes) needs."""
    tmp = f"{path}.tmp"
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
    except BaseException as e:  # a second Ctrl-C too: the old file stays, the temporary one goes
        with contextlib.suppress(OSError):
            os.remove(tmp)
        free = shutil.disk_usage(os.path.dirname(os.path.abspath(path))).free
        if isinstance(e, Exception) and (out_of_space(e) or free < size):
            raise DiskFull(path, free, size) from None
        raise
    os.replace(tmp, path)
    dir_fd = os.open(os.path.dirname(path) or ".", os.O_RDONLY)
    try:
        os.fsync(dir_fd)  # the rename itself survives a crash
    finally:
        os.close(dir_fd)


def write_json(path, obj):
    text = json.dumps(obj, indent=1).encode()
    write_atomically(path, lambda f: f.write(text), len(text))


def read_json(path):
    """A run file's JSON object; RunFileError when it is missing, unreadable or no object."""
    try:
        saved = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise RunFileError(f"no {Path(path).name} there (not a run folder)") from None
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise RunFileError(f"its {Path(path).name} cannot be read ({e})") from None
    if not isinstance(saved, dict):
        raise RunFileError(f"its {Path(path).name} holds no JSON object")
    return saved


class CsvLog:
    """Rows ({column: value}) appended to a CSV file, the header first when the file is empty. The file is opened
    for each write (a measurement's few rows), so that no handle outlives the run however it ends."""

    def __init__(self, path, columns, rows=None):
        """rows: the file is rewritten to the header and these (a resume keeps the rows up to its checkpoint)."""
        self.path, self.columns = path, tuple(columns)
        if rows is not None:
            text = io.StringIO()
            writer = csv.DictWriter(text, self.columns)
            writer.writeheader()
            writer.writerows(rows)
            data = text.getvalue().encode()
            write_atomically(path, lambda f: f.write(data), len(data))
        elif not os.path.exists(path) or os.path.getsize(path) == 0:
            with open(path, "a", newline="") as f:
                csv.writer(f).writerow(self.columns)

    def write(self, rows):
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, self.columns).writerows(rows)  # a key not among the columns is a ValueError


def read_rows(path):
    """(header, rows as {column: text}, dropped) of a CSV: a row with another number of fields than the header
    (cut short by a kill) is dropped and counted."""
    with open(path, newline="") as f:
        header, *lines = list(csv.reader(f)) or [[]]
    rows = [dict(zip(header, line)) for line in lines if len(line) == len(header)]
    return header, rows, len(lines) - len(rows)


def keep_rows_through(path, step):
    """Rewrites the CSV at `path` (if any) without its rows after global step `step`, which a resume recomputes."""
    if os.path.exists(path):
        header, rows, _ = read_rows(path)
        CsvLog(path, header, [r for r in rows if int(r["global_step"]) <= step])

"""The report's readers of a run's measurements: a CSV's columns by name and the TensorBoard scalars of a folder,
each damaged file warned about in a line, never a traceback."""
import contextlib
import csv

import numpy as np

from aeq_utils.atomic_files import read_rows
from aeq_utils.console import warn


def read_columns(path, columns):
    """{column: float array} of a CSV's rows, or None when it lacks a column or cannot be read. A row cut short
    (read_rows) or holding a non-number is dropped with a warning naming the file."""
    try:
        header, rows, dropped = read_rows(path)
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        warn(f"{path}: unreadable ({e})")
        return None
    missing = [c for c in columns if c not in header]
    if missing:
        warn(f"{path}: no column {', '.join(missing)}" if header else f"{path}: empty file")
        return None
    kept = []
    for row in rows:
        with contextlib.suppress(ValueError):  # a non-number
            kept.append([float(row[c]) for c in columns])
    dropped += len(rows) - len(kept)
    if dropped:
        warn(f"{path}: dropped {dropped} truncated or malformed row{'s' if dropped > 1 else ''}")
    table = np.array(kept, dtype=float).reshape(-1, len(columns))
    return dict(zip(columns, table.T))


def read_scalars(folder, tags):
    """{tag: (steps, values)} of the TensorBoard scalars among `tags` in a RunFolder's event files."""
    if not folder.has_events():
        return {}
    from tensorboard.backend.event_processing import event_accumulator

    # size_guidance 0 keeps every point: the default keeps a random sample, a different one per run
    acc = event_accumulator.EventAccumulator(str(folder.path), size_guidance={event_accumulator.SCALARS: 0})
    try:
        acc.Reload()
        return {tag: tuple(np.array([(e.step, e.value) for e in acc.Scalars(tag)], dtype=float).T)
                for tag in tags if tag in acc.Tags().get("scalars", [])}
    except Exception as e:  # the reader's errors on a damaged file are not documented: warn, never a traceback
        warn(f"{folder}: TensorBoard events unreadable ({type(e).__name__}: {e})")
        return {}

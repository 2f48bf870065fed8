"""The lines a script or the sweep prints that people and other programs read: warnings, the error lines (the
sweep's ledger reads them) and the [status] line (the sweep shows the last one of each running run)."""
import datetime
import sys

STATUS, ERROR = "[status] ", "error: "  # the starts of the lines a script prints for other programs
FIELD_SEPARATOR = "  "  # between a status line's fields


def warn(message, source=None):
    """One warning line on stderr; `source`: the library that gave it, where it is not ours."""
    print(f"warning ({source}): {message}" if source else f"warning: {message}", file=sys.stderr)


def error_lines(message):
    """Each problem of one refusal on its own line, as the scripts print it."""
    return "\n".join(ERROR + line for line in str(message).splitlines())


def status_line(step, total, steps_per_s, eta_basis, last_eval):
    """What a run without a terminal prints, e.g. "[status] step 12000/50000 (24%)  38.2 steps/s  ETA 0:16:35
    (learning phase)  last eval 1234.5 at step 10000"; last_eval: (step, return) or None."""
    eta = datetime.timedelta(seconds=round((total - step) / steps_per_s)) if steps_per_s > 0 else "-"
    evaluation = f"{last_eval[1]:.1f} at step {last_eval[0]}" if last_eval else "-"
    return STATUS + FIELD_SEPARATOR.join((f"step {step}/{total} ({100 * step // total}%)", f"{steps_per_s:.1f} steps/s",
                                          f"ETA {eta} ({eta_basis})", f"last eval {evaluation}"))


def parse_status_lines(text):
    """The fields of the last [status] line in a script's output, or None."""
    found = [line.split(STATUS, 1)[1].strip() for line in text.splitlines() if STATUS in line]
    return found[-1].split(FIELD_SEPARATOR) if found else None

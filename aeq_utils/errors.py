"""The scripts' and the sweep's exceptions, each carrying the exit code it ends the program with (scripts/sweep.py
reads a script's code to tell what became of a run)."""
import signal

from aeq_utils.console import error_lines

EXIT_ERROR = 1  # bad input (a line per problem), or a crash
EXIT_USAGE = 2  # a flag that does not parse (tyro's own code), or a bad flag after the sweep's --
EXIT_DIVERGED = 65  # EX_DATAERR: a loss went NaN or inf; the logs up to it are kept (rerunning repeats it)
EXIT_BUSY = 73  # EX_CANTCREAT: another process writes the run folder (it holds runs/NAME.lock); nothing written
EXIT_DISK_FULL = 74  # EX_IOERR: no space left for a file of the run; what was written before is kept
EXIT_REQUEUE = 75  # EX_TEMPFAIL: stopped by SIGTERM after writing a checkpoint; --resume continues the run
EXIT_INTERRUPTED = 130  # 128 + SIGINT: Ctrl-C (after writing a checkpoint, when checkpoints are on)
EXIT_SIGTERM = 143  # 128 + SIGTERM: stopped by SIGTERM without a checkpoint (--checkpoint-frequency 0)


class Ending(Exception):
    """An ending the program reports in its own lines (lines()) and exit code, never as a traceback."""
    exit_code = EXIT_ERROR

    def lines(self):
        return error_lines(self)


class UsageError(Ending):
    """What the program refuses to do, a line per problem, before it changes anything: bad flags, a run folder
    another process writes, a checkpoint that does not fit the resumed run, sacct not answering."""

    def __init__(self, message, exit_code=EXIT_ERROR):
        super().__init__(message)
        self.exit_code = exit_code


class RunFileError(ValueError):
    """A run folder's file that is missing or unreadable; the message says which and why."""


class TrainingDiverged(Ending):
    exit_code = EXIT_DIVERGED


class DiskFull(Ending):
    """No space left to write one of the run's files; a partial file is removed, the previous one kept."""
    exit_code = EXIT_DISK_FULL

    def __init__(self, where, free, needed=None):
        need = f", it needs about {needed / 1e6:.1f} MB" if needed is not None else ""
        super().__init__(f"no space left on the disk of {where} ({free / 1e6:.1f} MB free{need}): free some space; "
                         "the files written so far are kept (--resume continues a run from its last checkpoint)")


class Stopped(Ending):
    """A signal stopped the run after a whole step: SIGTERM (what Slurm sends before a preemption or at the time
    limit), or Ctrl-C while the run writes checkpoints. `resume`: the command that continues it (None: no
    checkpoint, --checkpoint-frequency 0)."""

    def __init__(self, step, signum, resume):
        interrupted = signum == signal.SIGINT
        self.exit_code = EXIT_INTERRUPTED if interrupted else EXIT_REQUEUE if resume else EXIT_SIGTERM
        what = "interrupted (Ctrl-C)" if interrupted else "preempted (SIGTERM)"
        super().__init__(f"{what} after step {step}: checkpoint written; continue with: {resume}" if resume else
                         f"terminated (SIGTERM) after step {step}, no checkpoint (--checkpoint-frequency 0); the "
                         "logs and evaluations.csv written so far are kept")

    def lines(self):
        return str(self)  # not an error: the run stopped as asked

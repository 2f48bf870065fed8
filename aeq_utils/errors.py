"""The scripts' exceptions and exit codes (scripts/sweep.py reads the codes to tell what became of a run)."""
import signal

EXIT_ERROR = 1  # bad input, one line on stderr before training starts (a flag tyro cannot parse: 2), or a crash
EXIT_DIVERGED = 65  # EX_DATAERR: a loss went NaN or inf; the logs up to it are kept (rerunning repeats it)
EXIT_BUSY = 73  # EX_CANTCREAT: another process writes the run folder (it holds runs/NAME.lock); nothing written
EXIT_DISK_FULL = 74  # EX_IOERR: no space left for a file of the run; what was written before is kept
EXIT_REQUEUE = 75  # EX_TEMPFAIL: stopped by SIGTERM after writing a checkpoint; --resume continues the run
EXIT_INTERRUPTED = 130  # 128 + SIGINT: Ctrl-C (after writing a checkpoint, when checkpoints are on)
EXIT_SIGTERM = 143  # 128 + SIGTERM: stopped by SIGTERM without a checkpoint (--checkpoint-frequency 0)


class UsageError(Exception):
    """Bad input, reported as one line before training starts (scripts/sweep.py exits with exit_code)."""

    def __init__(self, message, exit_code=EXIT_ERROR):
        super().__init__(message)
        self.exit_code = exit_code


class TrainingDiverged(Exception):
    pass


class DiskFull(Exception):
    """No space left to write one of the run's files; the partial file is removed, the previous one kept."""

    def __init__(self, path, needed, free):
        super().__init__(f"no space left on the disk of {path} ({free / 1e6:.1f} MB free, it needs about "
                         f"{needed / 1e6:.1f} MB): free some space, then continue the run with --resume (the "
                         "previous checkpoint and the logs written so far are kept)")


class Stopped(Exception):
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

"""The scripts' exceptions and exit codes (scripts/sweep.py reads the codes)."""
EXIT_REQUEUE = 75  # EX_TEMPFAIL: stopped by SIGTERM after writing a checkpoint; --resume continues the run
EXIT_SIGTERM = 143  # 128 + SIGTERM: stopped by SIGTERM without a checkpoint (--checkpoint-frequency 0)


class UsageError(Exception):
    """Bad input, reported as one line before training starts."""


class TrainingDiverged(Exception):
    pass


class Preempted(Exception):
    """SIGTERM (what Slurm sends before a preemption or at the time limit) stopped the run after a whole step."""

    def __init__(self, step, run_dir, checkpointed):
        self.exit_code = EXIT_REQUEUE if checkpointed else EXIT_SIGTERM
        super().__init__(f"preempted (SIGTERM) after step {step}: checkpoint written; continue with --resume {run_dir}"
                         if checkpointed else f"terminated (SIGTERM) after step {step}, no checkpoint "
                         f"(--checkpoint-frequency 0); the logs and evaluations.csv written so far are kept")

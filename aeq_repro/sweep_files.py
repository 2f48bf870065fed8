"""runs/sweep/, the sweep's own files, one SweepFiles per run (after submitit's JobPaths): its log, attempt record,
heartbeat, job marker, stop request and planning lock; beside them submitit's folder and the clock probe."""
from aeq_utils.run_folder import RUNS

FOLDER = RUNS / "sweep"
SUBMITIT = FOLDER / "submitit"  # submitit's own files (its job scripts, pickles and logs)
CLOCK_PROBE = FOLDER / ".now"  # touched to read the filesystem's clock, the one that stamps the heartbeats


class SweepFiles:
    """runs/sweep/NAME.*: what the sweep keeps of one run."""

    def __init__(self, name):
        self.name = name

    log = property(lambda self: FOLDER / f"{self.name}.log")  # the script's output, every attempt's
    attempts = property(lambda self: FOLDER / f"{self.name}.attempts.jsonl")  # the ledger
    heartbeat = property(lambda self: FOLDER / f"{self.name}.alive")  # touched while the job runs
    marker = property(lambda self: FOLDER / f"{self.name}.job")  # the executor and job id of its last job
    stop_request = property(lambda self: FOLDER / f"{self.name}.stop")  # the local sweep asks its job to stop
    planning_lock = property(lambda self: FOLDER / f"{self.name}.lock")  # held by the sweep that plans the run

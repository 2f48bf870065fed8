"""Runs a grid of training runs (env ids x seeds x the paper's rows), locally or as a Slurm job array.

    python scripts/sweep.py --table 1 --dry-run                  # each run's state and command
    python scripts/sweep.py --table 3 --jobs 2                   # two runs at a time on this machine
    python scripts/sweep.py --script aeq_td3.py --env-ids Hopper-v5 --seeds 1 2 --variants AEQ-TD3 TD3 \\
        -- --total-timesteps 100000                              # after --: the budget, flags for every run
    python scripts/sweep.py --table 2 --executor slurm --slurm.partition gpu --slurm.timeout-min 720

`--help` lists the options; docs/reproducing.md explains the states, the failures and Slurm. The code is in
aeq_repro/ (aeq_repro.sweep_cli).
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # aeq_repro, aeq_utils and the scripts
try:
    from aeq_repro.sweep_cli import main
except ModuleNotFoundError as e:
    sys.exit(f"error: {Path(__file__).resolve().parent.parent} is not a whole checkout of this repository ({e})")

if __name__ == "__main__":
    main()

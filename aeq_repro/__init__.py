"""The reproduction tools behind scripts/sweep.py and scripts/report.py, one job per module; the run folder they
read and the scripts write is aeq_utils/run_folder.py's.

- grid: the paper's rows (script, flags, colour, paper row) and grids; a grid's runs, GridRun (no torch)
- ledger: each run's attempts (appended, never rewritten), the one outcome vocabulary, the failure streak
- plan: a run's planned Args (the script's own tyro Args and check_args) and plan_run(): its state
- live: the sweeps' planning locks, which runs earlier sweeps still run (pid, heartbeat, sacct), [status] lines
- jobs: the job that runs a script (submitit) under its folder's lock and returns its Attempt; the executors
- cli: the sweep's command line and its planning
- execute: running the plan locally or on Slurm, following the jobs, the progress lines, the summary, the exit code
- estimate: what a dry run says the runs will cost here (each configuration measured briefly), and its warnings
- runs, tables, figures: the report's loading and grouping, scores and tables, figures (no torch)
"""

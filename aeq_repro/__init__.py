"""The reproduction tools behind scripts/sweep.py and scripts/report.py, one job per module; each run folder they
read and the scripts write is an aeq_utils.run_folder.RunFolder.

- grid: the paper's rows (script, flags, colour, paper row) and grids; a grid's runs, GridRun (no torch)
- sweep_files: runs/sweep/, the sweep's own files of each run (SweepFiles), submitit's folder
- ledger: the run states and attempt outcomes, each run's attempt record read back as Attempts, the failure streak
- plan: a run's planned Args (the script's own tyro Args and check_args) and plan_run(): its state
- live: the sweeps' planning locks, which runs earlier sweeps still run (pid, heartbeat, sacct), [status] lines
- jobs: the job that runs a script (submitit) under its folder's lock and returns its Attempt; the executors
- sweep_cli: the sweep's command line and its planning
- execute: running the plan locally or on Slurm, following the jobs, the progress lines, the summary, the exit code
- estimate: what a dry run says the runs will cost here (each configuration measured briefly), and its warnings
- run_files: the report's readers of a run's CSV columns and TensorBoard scalars (no torch)
- report_runs, tables, figures: the report's loading and grouping, scores and tables, figures (no torch)
"""

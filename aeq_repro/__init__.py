"""The reproduction tools behind scripts/sweep.py and scripts/report.py, one job per module.

- grid: the paper's rows (script, flags, colour, paper row) and grids; a grid's runs (no torch)
- ledger: each run's attempts (appended, never rewritten), what an exit means, the failure streak
- plan: a run's planned Args (the script's own tyro Args and check_args) and plan_run(): its state
- live: the per-run lock, which runs earlier sweeps still run (pid, heartbeat, sacct), the [status] lines
- jobs: the job that runs a script (submitit), the executors
- cli: the sweep's command line and one call of it
- runs, tables, figures: the report's loading and grouping, scores and tables, figures (no torch)
"""

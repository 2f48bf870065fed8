"""What aeq_td3.py and aeq_sac.py share and the paper's method does not define, as CleanRL keeps cleanrl_utils;
one job per module.

- errors: the exceptions, each with the exit code it ends the program with
- console: the lines people and programs read: warnings, error lines, the [status] line
- flags: a run's flags parsed by tyro (errors in one line, the closest flags to a mistyped one), a resumed run's
- checks: the flag checks both scripts share, the last that the env makes (its warnings held back)
- endings: main()'s endings, each in its own lines and exit code, and the signal handlers the loop reads
- run_folder: one run folder as a RunFolder (no torch): its files, args.json and final.json, finished or not, the
  checkpoint's step, moved-aside names, the lock; the run names' pattern, the score, which folders are runs
- atomic_files: files a kill leaves whole: atomic replacement, JSON, CSV rows appended by column name
- versions: the code, libraries and machine a run computed under (args.json's "versions")
- folder_lock: the flock that keeps one writer in a folder, handed from a sweep's job to its script
- training_run: the scripts' `Run`, one call per piece of the loop (TensorBoard, evaluations, status, checkpoints)
- memory: sizes the machine cannot hold, refused before anything is allocated
- checkpoint: exact checkpoint and resume (every RNG, the env recorder), what SIGTERM and Ctrl-C set
- bias: the estimation-bias meters (TD3's restored-state setting, REDQ's fresh-episode setting)
- sim_state: a MuJoCo simulator's exact state, saved with each transition for TD3's bias setting
- instruments: the familiarity tracker, and the bias meter and tracker as one call of the training loop
- kernels: the stock critic ensemble's hand-written forward and backward
- device: the device a run computes on, deterministic CUDA kernels, the device's name a checkpoint records
- mujoco_warnings: MuJoCo's warnings into the run folder, not the console or MUJOCO_LOG.TXT in the working folder

The package never imports the scripts: they pass in what it needs (their Args, their name, their classes).
"""

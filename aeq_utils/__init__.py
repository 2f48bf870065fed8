"""What aeq_td3.py and aeq_sac.py share and the paper's method does not define, as CleanRL keeps cleanrl_utils.

- errors: the scripts' exceptions and exit codes
- cli: the flags in (tyro, errors in one line), the checks both scripts share, a resumed run's flags, main()'s
  exit codes out
- run_folder: the run folder as a contract (no torch): its files and their layouts, atomic writes, when a run is
  finished, the [status] and error lines, and the lock that keeps one writer in a folder
- runs: the scripts' `Run`, one call per piece of the loop (TensorBoard, evaluations, status lines, checkpoints)
- memory: sizes the machine cannot hold, refused before anything is allocated
- checkpoint: exact checkpoint and resume (every RNG, the env recorder), what SIGTERM and Ctrl-C set
- bias: the estimation-bias meters (TD3's restored-state setting, REDQ's fresh-episode setting)
- sim_state: a MuJoCo simulator's exact state, saved with each transition for TD3's bias setting
- instruments: the familiarity tracker, and the bias meter and tracker as one call of the training loop
- kernels: the stock critic ensemble's hand-written forward and backward
- device: the device a run computes on, deterministic CUDA kernels, the device's name a checkpoint records
- mujoco_warnings: MuJoCo's warnings into the run folder, not the console or MUJOCO_LOG.TXT in the working folder

The package never imports the scripts: they pass in what it needs (their Args, their name, their agent).
"""

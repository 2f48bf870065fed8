"""What aeq_td3.py and aeq_sac.py share and the paper's method does not define, as CleanRL keeps cleanrl_utils.

- errors: the scripts' exceptions and exit codes
- runs: the run folder, its logs (TensorBoard, evaluations.csv, status lines), the common flag checks, main()'s
  exit codes
- checkpoint: exact checkpoint and resume (atomic writes, every RNG, the env recorder), SIGTERM
- bias: the estimation-bias meters (TD3's restored-state setting, REDQ's fresh-episode setting)
- instruments: the familiarity tracker, and the bias meter and tracker as one call of the training loop
- kernels: the stock critic ensemble's hand-written forward and backward

The package never imports the scripts: they pass in what it needs (their Args, their name, their agent).
"""

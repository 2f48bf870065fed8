"""The paper's instruments in a real run (Sections 5.3-5.4), as one call of the training loop: the estimation
bias every --bias-eval-frequency steps into bias.csv, and the tracked slots' familiarity every --track-frequency
steps into familiarity.csv; and the sampled batch's familiarity into TensorBoard. None changes the run it measures.
"""
import torch

from aeq_utils.bias import BIAS_SEED_OFFSET
from aeq_utils.atomic_files import CsvLog
from aeq_utils.run_folder import FAMILIARITY_COLUMNS, RunFolder


def log_batch_familiarity(writer, familiarity, global_step):
    """The sampled batch's F: a histogram and its 10/50/90th percentiles (theory/: near 1/H_C in a full buffer)."""
    writer.add_histogram("aeq/familiarity_batch", familiarity, global_step)
    levels = torch.tensor([0.1, 0.5, 0.9], device=familiarity.device)
    for level, value in zip((10, 50, 90), torch.quantile(familiarity.float(), levels).tolist()):
        writer.add_scalar(f"aeq/familiarity_p{level}", value, global_step)


class FamiliarityTracker:
    """Fig. 4 in a real run: the replay count and familiarity of chosen buffer slots, into familiarity.csv.

    A row per filled tracked slot: `transition` is the add number of the transition now in it (index +
    k * capacity), so a slot refilled after eviction shows a new value and its count restarts from 0.
    `familiarity` is Eq. 10 as the buffer defines it now, (count - 1) / c_max, and 0 while count is 0: the first
    draw gives F = 0 whatever c_max is (Fig. 4's curves start there), and `count` tells "never drawn" from
    "drawn once". Reading it (rb.slots) changes nothing.
    """

    def __init__(self, indices, path):
        self.indices = torch.tensor(sorted(set(indices)), dtype=torch.int64)
        self.log = CsvLog(path, FAMILIARITY_COLUMNS)

    def record(self, global_step, rb):
        added, counts, c_max = rb.slots(self.indices)
        self.log.write([{"global_step": global_step, "index": index, "transition": k, "count": c,
                         "familiarity": (c - 1) / c_max if c >= 1 else 0.0}
                        for index, k, c in zip(self.indices.tolist(), added.tolist(), counts.tolist()) if k >= 0])


class Instruments:
    """The bias meter (of the script's setting, `meter_class`) and the familiarity tracker the flags ask for."""

    def __init__(self, args, run_dir, meter_class, **meter_options):
        self.args = args
        self.meter = self.tracker = None
        if args.bias_eval_frequency:
            self.meter = meter_class(args.env_id, args.bias_eval_states, args.gamma, args.seed + BIAS_SEED_OFFSET,
                                     RunFolder(run_dir).bias_file, **meter_options)
        if args.track_indices:
            self.tracker = FamiliarityTracker(args.track_indices, RunFolder(run_dir).familiarity_file)
        self.components = {} if self.meter is None else {"bias_meter": self.meter}  # what a checkpoint saves

    def maybe_record(self, step, agent, rb, run):
        """After `step` environment steps: whichever measurement is due."""
        if self.meter is not None and step % self.args.bias_eval_frequency == 0:
            run.check_finite(step - 1)  # a NaN policy would drive the simulators
            self.meter.record(step, agent, rb, run.writer)
        if self.tracker is not None and step % self.args.track_frequency == 0:
            self.tracker.record(step, rb)

    def scalars_at(self, step):
        return {} if self.meter is None else self.meter.scalars_at(step)

    def close(self):
        if self.meter is not None:  # its simulators (the CSVs hold no open file)
            self.meter.close()

"""A training run's folder and what it writes: TensorBoard, evaluations.csv, args.json, final.json, the checkpoint.

The scripts' train() makes a `Run`, hands it the components a checkpoint saves (`start`), then calls one method
per piece of the loop: `log_episode`, `record` (a step's update statistics), `log_training`, `evaluation_due` /
`log_evaluation`, `maybe_checkpoint`, and `finish`.
"""
import contextlib
import csv
import io
import math
import os
import signal
import sys
import time
from dataclasses import asdict, fields, replace

import gymnasium as gym
import numpy as np
import torch
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm


from aeq_utils.checkpoint import (CHECKPOINT, FINAL, Sigterm, checkpoint_due, keep_rows_through, load_checkpoint,
                                  remove_if_present, restore_training_state, save_checkpoint, training_state,
                                  write_atomically, write_json)
from aeq_utils.errors import Preempted, TrainingDiverged, UsageError
from aeq_utils.sim_state import has_sim_state

LOG_EVERY = 100  # steps between TensorBoard writes (each one synchronises with the device)
MAX_SEED = 2**32 - 1 - 100
WATCHED_LOSSES = ("losses/qf_loss", "losses/actor_loss")  # a NaN or inf in either stops the run


def flag(name):
    return f"--{name.replace('_', '-')}"


def check_run_args(args, positive, non_negative):
    """The checks of the flags both scripts share (UsageError names the first bad one)."""
    for f in fields(args):
        value = getattr(args, f.name)
        if isinstance(value, float) and not math.isfinite(value):
            raise UsageError(f"{flag(f.name)} must be finite, got {value}")
    for name in positive:
        if getattr(args, name) <= 0:
            raise UsageError(f"{flag(name)} must be positive, got {getattr(args, name)}")
    for name in non_negative:
        if getattr(args, name) < 0:
            raise UsageError(f"{flag(name)} must not be negative, got {getattr(args, name)}")
    if not 0 <= args.seed <= MAX_SEED:  # numpy's global seed takes [0, 2**32); the eval env uses seed + 100
        raise UsageError(f"--seed must lie in [0, {MAX_SEED}], got {args.seed}")
    if args.run_name is not None and (not args.run_name or os.sep in args.run_name or args.run_name in (".", "..")):
        raise UsageError(f"--run-name {args.run_name!r} must be a plain folder name (no {os.sep!r})")
    if not 0 < args.gamma <= 1:
        raise UsageError(f"--gamma must lie in (0, 1], got {args.gamma}")
    if args.tau > 1:
        raise UsageError(f"--tau must lie in (0, 1], got {args.tau}")
    if args.batch_size > args.buffer_size:
        raise UsageError(f"--batch-size {args.batch_size} is larger than --buffer-size {args.buffer_size}")
    if args.learning_starts >= args.total_timesteps:
        raise UsageError(f"--learning-starts {args.learning_starts} is not before the last step "
                         f"(--total-timesteps {args.total_timesteps}): nothing would be learned")
    for name, what in (("eval_frequency", "the run would never be evaluated"),
                       ("bias_eval_frequency", "the bias would never be measured")):
        if getattr(args, name) > args.total_timesteps:
            raise UsageError(f"{flag(name)} {getattr(args, name)} exceeds --total-timesteps "
                             f"{args.total_timesteps}: {what}")
    for index in args.track_indices:
        if not 0 <= index < args.buffer_size:
            raise UsageError(f"--track-indices {index} is not a slot of the buffer (0 .. --buffer-size - 1 = "
                             f"{args.buffer_size - 1})")
    if args.capture_video and args.checkpoint_frequency > 0:  # a resumed RecordVideo would restart its episode count
        raise UsageError("--capture-video cannot be checkpointed: drop it or --checkpoint-frequency")
    if args.track:
        try:
            import wandb  # noqa: F401
        except ImportError:
            raise UsageError("--track needs wandb: pip install wandb") from None


def check_env(args, algorithm):
    """Refuses an env id that does not make, or whose spaces the scripts cannot use."""
    try:
        env = gym.make(args.env_id)
    except (gym.error.Error, ImportError) as e:  # ImportError: an id "module:Env" naming a missing module
        raise UsageError(f"--env-id {args.env_id}: {e}") from None
    try:
        if not isinstance(env.action_space, gym.spaces.Box):
            raise UsageError(f"--env-id {args.env_id} has {type(env.action_space).__name__} actions; {algorithm} "
                             "needs continuous (Box) actions")
        if not isinstance(env.observation_space, gym.spaces.Box):
            raise UsageError(f"--env-id {args.env_id} has {type(env.observation_space).__name__} observations; "
                             f"{algorithm} needs flat (Box) observations")
        if args.bias_eval_frequency and not has_sim_state(env):
            raise UsageError(f"--bias-eval-frequency needs a MuJoCo env (it restores simulator states); --env-id "
                             f"{args.env_id} has none")
    finally:
        env.close()


@contextlib.contextmanager
def exit_codes():
    """main()'s endings: bad input and divergence give one line and exit 1, SIGTERM exits 75 after a checkpoint
    (143 without one), Ctrl-C keeps what was written. Installs the SIGTERM handler the loop reads."""
    signal.signal(signal.SIGTERM, Sigterm.handle)
    try:
        yield
    except (UsageError, TrainingDiverged) as e:
        sys.exit(f"error: {e}")
    except Preempted as e:
        print(e, file=sys.stderr)
        sys.exit(e.exit_code)
    except KeyboardInterrupt:
        sys.exit("interrupted: the logs and evaluations.csv written so far are kept")


class CsvLog:
    """Rows appended to a CSV file, each flushed at once; the header is written when the file is empty."""

    def __init__(self, path, columns):
        self.file = open(path, "a", newline="")
        self.writer = csv.writer(self.file)
        if self.file.tell() == 0:
            self.writer.writerow(columns)
            self.file.flush()

    def write(self, rows):
        self.writer.writerows(rows)
        self.file.flush()

    def close(self):
        self.file.close()


def log_familiarity_distribution(writer, familiarity, global_step):
    """The sampled batch's F: a histogram and its 10/50/90th percentiles (theory/: near 1/H_C in a full buffer)."""
    writer.add_histogram("aeq/familiarity_batch", familiarity, global_step)
    levels = torch.tensor([0.1, 0.5, 0.9], device=familiarity.device)
    for level, value in zip((10, 50, 90), torch.quantile(familiarity.float(), levels).tolist()):
        writer.add_scalar(f"aeq/familiarity_p{level}", value, global_step)


def open_evaluations(run_dir, rows):
    """evaluations.csv holding the header and `rows`, open for appending (a resume drops the rows after its
    checkpoint)."""
    path, text = f"{run_dir}/evaluations.csv", io.StringIO()
    csv.writer(text).writerows([["global_step", "return_mean", "return_std", "length_mean"], *rows])
    write_atomically(path, lambda f: f.write(text.getvalue().encode()))
    eval_file = open(path, "a", newline="")
    return eval_file, csv.writer(eval_file)


def resume_tensorboard(run_dir, step, scalars):
    """A writer that hides what the interrupted run logged from `step` on (it is recomputed). `scalars` were
    logged at `step` itself before the checkpoint (an evaluation, a bias measurement), but purge_step hides them
    too, so they are logged again."""
    writer = SummaryWriter(run_dir, purge_step=step)
    for tag, value in scalars.items():
        writer.add_scalar(tag, value, step)
    return writer


class Run:
    """runs/{run_name}: made here (never shared with another run), or the --resume folder with its checkpoint."""

    def __init__(self, args, script):
        self.args, self.script, self.ckpt = args, script, None
        if args.resume is None:
            self.name = args.run_name or f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
            self.dir = f"runs/{self.name}"
            os.makedirs("runs", exist_ok=True)
            try:
                os.mkdir(self.dir)  # atomic: of two runs given one name, one gets this error
            except FileExistsError:  # never write into another run's logs
                raise UsageError(f"{self.dir} already exists: choose another --run-name" if args.run_name else
                                 f"{self.dir} already exists: a run with this env, name and seed started this "
                                 "second") from None
        else:
            self.dir, self.name = args.resume, os.path.basename(os.path.normpath(args.resume))
            self.ckpt = load_checkpoint(self.dir, args, script)
            for instrument_csv in ("bias.csv", "familiarity.csv"):  # they append: drop what came after the checkpoint
                keep_rows_through(f"{self.dir}/{instrument_csv}", self.ckpt["global_step"])
        if args.track:
            import wandb

            wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, sync_tensorboard=True,
                       config=vars(args), name=self.name, monitor_gym=True, save_code=True)

    def start(self, components, obs, instruments, device):
        """Restores the components from the checkpoint, if resuming, and opens the logs; returns the observation
        to act on. `components` are what a checkpoint saves and restores (each has state_dict/load_state_dict)."""
        args = self.args
        self.components, self.instruments = {**components, **instruments.components}, instruments
        self.nonfinite = torch.zeros((), dtype=torch.bool, device=device)  # set on device, read when logging
        self.latest, self.eval_rows, self.start_step, wall_time = {}, [], 0, 0.0
        if self.ckpt is not None:
            self.start_step, loop = restore_training_state(self.ckpt, self.components, device)
            obs, self.eval_rows, self.nonfinite = loop["obs"].cpu().numpy(), loop["evaluations"], loop["nonfinite"]
            self.latest, wall_time = loop["latest"], loop["wall_time_s"]
            remove_if_present(f"{self.dir}/{FINAL}", f"{self.dir}/{CHECKPOINT}.tmp")
            last_eval = self.eval_rows[-1] if self.eval_rows else None
            relog = {"eval/return_mean": last_eval[1]} if last_eval and last_eval[0] == self.start_step else {}
            relog.update(instruments.scalars_at(self.start_step))
            self.writer = resume_tensorboard(self.dir, self.start_step, relog)
        else:
            self.writer = SummaryWriter(self.dir)
            self.writer.add_text("hyperparameters",
                                 "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()))
        # what scripts/report.py and a resume read back (a resume may have raised --total-timesteps)
        write_json(f"{self.dir}/args.json", {"script": self.script, "args": asdict(replace(args, resume=None))})
        self.eval_file, self.eval_csv = open_evaluations(self.dir, self.eval_rows)
        self.start_time = time.time() - wall_time
        self.progress = tqdm(range(self.start_step, args.total_timesteps), initial=self.start_step,
                             total=args.total_timesteps, disable=not sys.stdout.isatty(), mininterval=1.0)
        return obs

    def steps(self):
        """The global steps still to run."""
        return self.progress

    def log_episode(self, global_step, episode):
        """RecordEpisodeStatistics' info of an episode that ended at this step (None if none did)."""
        if episode is not None:
            self.writer.add_scalar("charts/episodic_return", episode["r"], global_step)
            self.writer.add_scalar("charts/episodic_length", episode["l"], global_step)
            self.progress.set_postfix(episodic_return=f"{float(episode['r']):.1f}", refresh=False)

    def record(self, stats):
        """One update's statistics (device tensors): kept for the next TensorBoard write, the losses watched for
        NaN or inf without a host sync."""
        for name in WATCHED_LOSSES:
            if name in stats:
                self.nonfinite |= ~torch.isfinite(stats[name])
        self.latest.update(stats)

    def check_finite(self, global_step):
        """Stops a run whose losses went NaN or inf (one host sync)."""
        if self.nonfinite.item():
            raise TrainingDiverged(f"training diverged by step {global_step}: a critic or actor loss is NaN or inf "
                                   f"(the logs so far are in {self.dir})")

    def log_training(self, global_step, rb, data):
        """Every LOG_EVERY steps: the divergence check and the latest statistics, into TensorBoard."""
        if global_step % LOG_EVERY:
            return
        self.check_finite(global_step)
        for name, value in self.latest.items():
            self.writer.add_scalar(name, value.item(), global_step)
        self.writer.add_scalar("aeq/max_count", rb.max_count.item(), global_step)
        log_familiarity_distribution(self.writer, data.familiarity, global_step)
        self.writer.add_scalar("charts/SPS", int(global_step / (time.time() - self.start_time)), global_step)

    def evaluation_due(self, step):
        """Whether to evaluate after `step` steps; first stops a diverged run (a NaN policy is never evaluated)."""
        if step % self.args.eval_frequency:
            return False
        self.check_finite(step - 1)
        return True

    def log_evaluation(self, step, returns, lengths):
        self.eval_rows.append([step, float(returns.mean()), float(returns.std()), float(lengths.mean())])
        self.eval_csv.writerow(self.eval_rows[-1])
        self.eval_file.flush()
        self.writer.add_scalar("eval/return_mean", returns.mean(), step)

    def maybe_checkpoint(self, step, obs):
        """Writes the checkpoint when one is due after `step` steps; after a SIGTERM, also stops the run."""
        stopping = Sigterm.received  # read once: a SIGTERM landing after this is handled after the next step
        if checkpoint_due(step, self.args, stopping):
            self.writer.flush()  # the logs up to the checkpoint are on disk before it is
            loop = {"obs": torch.as_tensor(obs), "evaluations": self.eval_rows, "nonfinite": self.nonfinite,
                    "latest": self.latest, "wall_time_s": time.time() - self.start_time}
            save_checkpoint(f"{self.dir}/{CHECKPOINT}",
                            training_state(self.script, step, self.args, self.components, loop))
        if stopping:
            raise Preempted(step, self.dir, checkpointed=self.args.checkpoint_frequency > 0)

    def finish(self, model):
        """The paper's final score, the mean of the last 10 evaluations; `model` (state dicts) goes into
        --save-model's file. final.json, written last, marks the run done."""
        args = self.args
        self.check_finite(args.total_timesteps)
        final_score = float(np.mean([row[1] for row in self.eval_rows[-10:]]))
        self.writer.add_scalar("eval/final_score", final_score, args.total_timesteps)
        print(f"final score (mean of the last {min(10, len(self.eval_rows))} evaluations): {final_score:.2f}")
        if args.save_model:
            model_path = f"{self.dir}/{args.exp_name}.cleanrl_model"
            torch.save({"args": asdict(args), **model}, model_path + ".tmp")
            os.replace(model_path + ".tmp", model_path)  # never leave a half-written checkpoint
            print(f"model saved to {model_path}")
        write_json(f"{self.dir}/{FINAL}", {"final_score": final_score, "global_step": args.total_timesteps,
                                           "wall_time_s": time.time() - self.start_time})
        return final_score

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.progress.close()
        self.eval_file.close()
        self.instruments.close()
        self.writer.close()
        for component in self.components.values():
            if isinstance(component, gym.Env):
                component.close()

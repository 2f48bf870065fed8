"""The scripts' `Run`: their run folder made (or the --resume one taken) and held, and what a run writes into it
(TensorBoard, evaluations.csv, args.json, final.json, the checkpoint) through its RunFolder.

The scripts' train() makes a `Run`, hands it the components a checkpoint saves (`start`), then calls one method
per piece of the loop: `log_episode`, `record` (a step's update statistics), `log_training`, `evaluation_due` /
`log_evaluation`, `maybe_checkpoint`, and `finish`.
"""
import os
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import gymnasium as gym
import torch
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from aeq_utils.atomic_files import write_atomically
from aeq_utils.checkpoint import (Stop, load_checkpoint, restore_training_state, save_checkpoint, tensor_bytes,
                                  to_device, training_state)
from aeq_utils.console import status_line
from aeq_utils.device import machine
from aeq_utils.errors import Stopped, TrainingDiverged
from aeq_utils.instruments import log_batch_familiarity
from aeq_utils.memory import check_fits
from aeq_utils.mujoco_warnings import mujoco_warnings_into
from aeq_utils.run_folder import SCORE_WINDOW, Evaluation, Final, RunFolder, default_name, score, score_steps

LOG_EVERY = 100  # steps between TensorBoard writes (each one synchronises with the device)
WATCHED_LOSSES = ("losses/qf_loss", "losses/actor_loss")  # a NaN or inf in either stops the run
STATUS_EVERY_S = 300  # without a terminal: a status line at every evaluation and at least this often


def resume_line(step, total, eval_frequency):
    """What a resume prints: "resumed from step k (of n)", and, when the steps left reach no evaluation, that the
    final score will not move (a resume from 600 to 700 with an evaluation every 300 adds none)."""
    line = f"resumed from step {step} (of {total})"
    if total // eval_frequency == step // eval_frequency:
        line += (f": the {total - step} steps left add no evaluation (one every {eval_frequency} steps), so the final "
                 "score is that of the evaluations already made")
    return line


def curve_line(evaluations):
    """The evaluations' rise in one line: the first, the best and the last, each with its step."""
    first, last = evaluations[0], evaluations[-1]
    best = max(evaluations, key=lambda e: e.return_mean)
    return (f"evaluation return: first {first.return_mean:.1f} (step {first.global_step}), best {best.return_mean:.1f}"
            f" (step {best.global_step}), last {last.return_mean:.1f} (step {last.global_step})")


class Run:
    """runs/{run_name}: made here (never shared with another run), or the --resume folder with its checkpoint; in
    both, held by this process alone (RunFolder.hold) until the run ends."""

    def __init__(self, args, script, device, critic_class, buffer_class):
        """The classes: the script's CriticEnsemble and ReplayBuffer, whose sizes check_fits measures."""
        self.args, self.script, self.device, self.ckpt = args, script, device, None
        # a size the machine cannot hold, refused before anything is allocated or written
        check_fits(args, device, critic_class, buffer_class)
        if args.resume is None:
            self.folder, self.lock = RunFolder.make(args.run_name, default_name(args.env_id, args.exp_name, args.seed))
        else:
            self.folder = RunFolder(args.resume)
            self.lock = self.folder.hold()
        self.dir, self.name, self.video_folder = self.folder.path, self.folder.name, self.folder.videos
        self.closers = [self.lock.close]  # what __exit__ closes, last opened first: the lock last
        try:
            if args.resume is not None:
                self.ckpt = load_checkpoint(self.folder, args, script)
                self.folder.keep_instrument_rows_through(self.ckpt["global_step"])  # they append
            self.closers.append(mujoco_warnings_into(self.dir).detach)  # not the console, nor MUJOCO_LOG.TXT
            if args.track:
                import wandb

                wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, sync_tensorboard=True,
                           config=vars(args), name=self.name, monitor_gym=True, save_code=True, dir=self.dir)
        except BaseException:
            self.__exit__()
            raise

    def start(self, components, obs, instruments):
        """Restores the components from the checkpoint, if resuming, and opens the logs; returns the observation
        to act on. `components` are what a checkpoint saves and restores (each has state_dict/load_state_dict).
        Called inside `with run:`, which closes what it opened if it fails."""
        self.closers += [instruments.close, *(c.close for c in components.values() if isinstance(c, gym.Env))]
        args, device, self.components = self.args, self.device, {**components, **instruments.components}
        self.nonfinite = torch.zeros((), dtype=torch.bool, device=device)  # set on device, read when logging
        self.latest, self.eval_rows, self.start_step, wall_time = {}, [], 0, 0.0
        print(f"run folder: {self.dir}", flush=True)
        script = sys.argv[0] if os.path.basename(sys.argv[0]) == f"{self.script}.py" else f"{self.script}.py"
        Stop.folder = self.folder
        Stop.resume = f"python {script} --resume {self.dir}" if args.checkpoint_frequency else None
        if self.ckpt is not None:
            self.start_step, loop = restore_training_state(self.ckpt, self.components, device)
            obs, self.nonfinite = loop["obs"].cpu().numpy(), loop["nonfinite"]
            self.eval_rows = [Evaluation(*row) for row in loop["evaluations"]]  # plain lists in the checkpoint
            wall_time = loop["wall_time_s"]
            # a checkpoint of commit 38c59f2 or before (the scripts alone) kept only TD3's last actor loss
            self.latest = loop.get("latest", {} if loop.get("actor_loss") is None else
                                   {"losses/actor_loss": loop["actor_loss"]})
            for stale in (self.folder.final_file, Path(f"{self.folder.checkpoint_file}.tmp")):
                stale.unlink(missing_ok=True)
            last = self.eval_rows[-1] if self.eval_rows else None
            relog = {"eval/return_mean": last.return_mean} if last and last.global_step == self.start_step else {}
            relog.update(instruments.scalars_at(self.start_step))
            # purge_step hides what the interrupted run logged from its step on (recomputed), and with it what it
            # logged at that step before the checkpoint (an evaluation, a bias measurement): logged again
            self.writer = SummaryWriter(self.dir, purge_step=self.start_step)
            self.closers.append(self.writer.close)
            for tag, value in relog.items():
                self.writer.add_scalar(tag, value, self.start_step)
            print(resume_line(self.start_step, args.total_timesteps, args.eval_frequency), flush=True)
        else:
            self.writer = SummaryWriter(self.dir)
            self.closers.append(self.writer.close)
            self.writer.add_text("hyperparameters",
                                 "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()))
        # what scripts/report.py and a resume read back (a resume may have raised --total-timesteps)
        self.folder.write_args(self.script, asdict(replace(args, resume=None)), machine(device),
                               self.start_step if self.ckpt is not None else None)
        self.evaluations = self.folder.evaluations_log(self.eval_rows)
        self.start_time = time.time() - wall_time
        self.progress = tqdm(range(self.start_step, args.total_timesteps), initial=self.start_step,
                             total=args.total_timesteps, disable=not sys.stdout.isatty(), mininterval=1.0)
        self.closers.append(self.progress.close)
        self.last_status_time = time.monotonic()
        self.phase_start = (self.start_step, self.last_status_time)  # the step and time the speed is measured from
        return obs

    def steps(self):
        """The global steps still to run. Without a terminal (a sweep's log, Slurm's output) the progress bar is
        off: a status line every STATUS_EVERY_S seconds instead."""
        for global_step in self.progress:
            if global_step == self.args.learning_starts:  # the learning phase's speed, measured from here
                self.phase_start = (global_step, time.monotonic())
            yield global_step
            if self.progress.disable and time.monotonic() - self.last_status_time >= STATUS_EVERY_S:
                self.print_status(global_step + 1)

    def print_status(self, step):
        now = time.monotonic()
        rate = (step - self.phase_start[0]) / max(now - self.phase_start[1], 1e-9)
        basis = ("learning phase" if step > self.args.learning_starts
                 else "at the random phase's speed: learning steps are slower")
        last = self.eval_rows[-1] if self.eval_rows else None
        print(status_line(step, self.args.total_timesteps, rate, basis,
                          last and (last.global_step, last.return_mean)), flush=True)
        self.last_status_time = now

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
        log_batch_familiarity(self.writer, data.familiarity, global_step)
        self.writer.add_scalar("charts/SPS", int(global_step / (time.time() - self.start_time)), global_step)

    def evaluation_due(self, step):
        """Whether to evaluate after `step` steps; first stops a diverged run (a NaN policy is never evaluated)."""
        if step % self.args.eval_frequency:
            return False
        self.check_finite(step - 1)
        return True

    def log_evaluation(self, step, returns, lengths):
        self.eval_rows.append(Evaluation(step, float(returns.mean()), float(returns.std()), float(lengths.mean())))
        self.evaluations.write([self.eval_rows[-1]._asdict()])
        self.writer.add_scalar("eval/return_mean", returns.mean(), step)
        if self.progress.disable:
            self.print_status(step)

    def maybe_checkpoint(self, step, obs):
        """Writes the checkpoint when one is due after `step` steps; after a SIGTERM or Ctrl-C (Stop), also stops
        the run."""
        stopping = Stop.requested  # read once: a signal landing after this is handled after the next step
        every = self.args.checkpoint_frequency
        if every > 0 and (step % every == 0 or step == self.args.total_timesteps or stopping):
            self.writer.flush()  # the logs up to the checkpoint are on disk before it is
            loop = {"obs": torch.as_tensor(obs), "evaluations": [list(e) for e in self.eval_rows],
                    "nonfinite": self.nonfinite, "latest": self.latest, "wall_time_s": time.time() - self.start_time}
            save_checkpoint(self.folder.checkpoint_file,
                            training_state(self.script, step, self.args, self.components, loop, self.device))
        if stopping:
            raise Stopped(step, stopping, Stop.resume)

    def finish(self, model):
        """The paper's final score, the mean of the last 10 evaluations; `model` ({name: a network or a tensor})
        goes into --save-model's file, each network's state dict with its constructor's sizes (`sizes`), so that
        it rebuilds from the file alone. final.json, written last, marks the run done."""
        args = self.args
        self.check_finite(args.total_timesteps)
        final_score = score(e.return_mean for e in self.eval_rows)
        self.writer.add_scalar("eval/final_score", final_score, args.total_timesteps)
        print(curve_line(self.eval_rows))
        print(f"final score (mean of the last {len(self.eval_rows[-SCORE_WINDOW:])} evaluations, "
              f"{score_steps(e.global_step for e in self.eval_rows)}): {final_score:.2f}")
        if args.save_model:
            model_path = self.folder.model_file(args.exp_name)
            state = {k: part.state_dict() if isinstance(part, torch.nn.Module) else part.detach()
                     for k, part in model.items()}
            sizes = {k: part.sizes for k, part in model.items() if isinstance(part, torch.nn.Module)}
            saved = {"args": asdict(args), **to_device(state, "cpu"), "sizes": sizes}  # loads without a GPU too
            write_atomically(model_path, lambda f: torch.save(saved, f), tensor_bytes(saved))
            print(f"model saved to {model_path}")
        self.folder.write_final(Final(final_score, args.total_timesteps, time.time() - self.start_time))
        return final_score

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        """Closes the logs, the instruments, the envs and the folder's lock, however the run ended."""
        while self.closers:
            self.closers.pop()()

"""MuJoCo's warnings, written into the run folder instead of the console and the working folder.

MuJoCo's default handler prints each warning to stdout and appends it to MUJOCO_LOG.TXT in the current folder:
gymnasium's HalfCheetah-v5 XML sets the deprecated `settotalmass`, so every env made of it warned, before any
line of ours. A Python handler (mujoco.set_mju_user_warning) replaces both: each distinct warning goes once into
`runs/{run_name}/mujoco_warnings.txt`. Those given before the run folder exists (the flag checks make an env) are
kept until it does, and dropped if the run stops at a bad input. A warning that matters to the run shows in it
anyway (an unstable simulation makes the losses NaN, which stops the run with its own message).
"""
import contextlib

import mujoco

from aeq_utils.run_folder import RunFolder


class MujocoWarnings:
    """mju_user_warning: each distinct message once, into the run folder's file, or held until there is one."""

    def __init__(self):
        self.seen, self.pending, self.path = set(), [], None

    def __call__(self, message):
        if message in self.seen:  # e.g. the bias meter's 1000 envs, each warning the same
            return
        self.seen.add(message)
        if self.path is None:
            self.pending.append(message)
        else:
            self.write([message])

    def write(self, messages):
        with open(self.path, "a") as f:
            f.writelines(f"MuJoCo warning: {m.strip()}\n" for m in messages)

    def into(self, run_dir):
        """From now on, into run_dir's mujoco_warnings.txt, starting with the warnings held so far."""
        self.path = RunFolder(run_dir).mujoco_warnings_file
        if self.pending:
            self.write(self.pending)
        self.pending = []

    def detach(self):
        """The run is over: its folder takes no more; later warnings are held for the next run."""
        self.path, self.seen, self.pending = None, set(), []


@contextlib.contextmanager
def mujoco_warnings_held():
    """A fresh handler for one main() (a previous run in this process leaves nothing in it); the previous
    handler is put back after."""
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(MujocoWarnings())
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)


def mujoco_warnings_into(run_dir):
    """Routes MuJoCo's warnings into run_dir (installing the handler when train() runs without main(), as the
    tests call it); returns the handler, whose detach() the run calls when it ends."""
    handler = mujoco.get_mju_user_warning()
    if not isinstance(handler, MujocoWarnings):
        handler = MujocoWarnings()
        mujoco.set_mju_user_warning(handler)
    handler.into(run_dir)
    return handler

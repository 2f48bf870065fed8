"""Exact checkpoint and resume: a run killed at any step after its first checkpoint and resumed writes, on the
CPU, the same files as the run never interrupted.

A checkpoint holds every component's state_dict() (agent, replay buffer, envs, bias meter), the training loop's
own variables and every global RNG; it is written atomically. The envs are rebuilt by replaying their current
episode (`EpisodeRecorder`). SIGTERM and Ctrl-C stop the loop after a whole step, with a checkpoint when they
are on (`Stop`).
"""
import pickle
import random
import signal
from dataclasses import asdict, fields

import gymnasium as gym
import numpy as np
import torch

from aeq_utils.device import device_name
from aeq_utils.errors import UsageError
from aeq_utils.flags import FREE_ON_RESUME
from aeq_utils.atomic_files import write_atomically
from aeq_utils.console import warn


class Stop:
    """Set by the signal handlers main() installs: the training loop stops after the step it is in, with a
    checkpoint of it when checkpoints are on. SIGTERM always waits for the step; Ctrl-C does only while the run
    writes checkpoints, and a second Ctrl-C stops at once."""
    requested = None  # the signal that asked the loop to stop
    folder = resume = None  # the run's RunFolder once it trains; its resume command when it writes checkpoints

    @classmethod
    def handle(cls, signum, frame):
        if signum == signal.SIGINT and (cls.resume is None or cls.requested is not None):
            raise KeyboardInterrupt
        cls.requested = signum

    @classmethod
    def interrupted(cls):
        """What a Ctrl-C that stopped the run at once says about going on."""
        if cls.folder is None:
            return "interrupted"
        if cls.resume is None:
            return (f"interrupted: the logs and evaluations.csv written so far are kept in {cls.folder}; the run "
                    "cannot be resumed, it wrote no checkpoints (--checkpoint-frequency K would have allowed it)")
        if not cls.folder.checkpoint_file.exists():
            return "interrupted again, before the first checkpoint: the run cannot be resumed"
        return f"interrupted again: the previous checkpoint is kept; continue with: {cls.resume}"


def rng_state(generator: np.random.Generator):
    return generator.bit_generator.state  # a dict of str and int: loads with torch.load(weights_only=True)


class EpisodeRecorder(gym.Wrapper):
    """Records what rebuilds the env's state exactly: the RNG state its last reset drew from, and the actions since.

    A MuJoCo env inside an episode holds more than qpos/qvel (time, the solver's warmstart, TimeLimit's and
    RecordEpisodeStatistics' counters); replaying the episode from the same reset rebuilds all of it, for any
    env whose reset depends only on its RNG and whose steps are deterministic (Gymnasium's MuJoCo tasks).
    """

    def reset(self, *, seed=None, options=None):  # the scripts pass no options, so none are recorded
        self._reset_seed = seed
        self._reset_rng = None if seed is not None else rng_state(self.unwrapped.np_random)
        self._actions, self._done = [], False
        self._obs, info = self.env.reset(seed=seed, options=options)
        return self._obs, info

    def step(self, action):
        self._actions.append(np.array(action, copy=True))
        self._obs, reward, terminated, truncated, info = self.env.step(action)
        self._done = terminated or truncated
        return self._obs, reward, terminated, truncated, info

    def state_dict(self):
        if self._done:  # the next reset draws from the RNG as it is now: nothing to replay
            replay = {"seed": None, "rng": rng_state(self.unwrapped.np_random), "actions": None, "obs": None}
        else:
            replay = {"seed": self._reset_seed, "rng": self._reset_rng,
                      "actions": torch.as_tensor(np.array(self._actions)), "obs": torch.as_tensor(self._obs)}
        return {**replay, "action_space_rng": rng_state(self.action_space.np_random)}

    def load_state_dict(self, state):
        if state["seed"] is None:
            self.unwrapped.np_random.bit_generator.state = state["rng"]
        if state["actions"] is None:
            self._done = True
        else:
            self.reset(seed=state["seed"])
            for action in state["actions"]:
                self.step(action.numpy())
            if not np.array_equal(self._obs, state["obs"].numpy()):
                raise UsageError(f"{self.spec.id if self.spec else self.unwrapped} did not replay to its saved state: "
                                 "resuming needs an env whose reset depends only on its RNG and whose steps are "
                                 "deterministic")
        self.action_space.np_random.bit_generator.state = state["action_space_rng"]


def tensor_bytes(obj):
    """The bytes of the tensors in a nested state: about what torch.save writes."""
    if isinstance(obj, torch.Tensor):
        return obj.nelement() * obj.element_size()
    if isinstance(obj, dict):
        return sum(tensor_bytes(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(tensor_bytes(v) for v in obj)
    return 0


def global_rng_state(device):
    """Every global random stream the run draws from: CUDA's only where it computes on CUDA."""
    np_state = np.random.get_state(legacy=False)
    np_state["state"]["key"] = np_state["state"]["key"].tolist()  # plain ints, for torch.load(weights_only=True)
    return {"python": random.getstate(), "numpy": np_state, "torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state_all() if torch.device(device).type == "cuda" else []}


def set_global_rng_state(state, device):
    random.setstate(state["python"])
    np_state = state["numpy"]
    np.random.set_state({**np_state, "state": {**np_state["state"],
                                               "key": np.array(np_state["state"]["key"], dtype=np.uint32)}})
    torch.set_rng_state(state["torch"])
    if torch.device(device).type != "cuda":
        return
    if len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])
    else:  # the CUDA draws (TD3's noise, SAC's actions, the batches) start from the seed's stream instead
        warn(f"the checkpoint holds the CUDA random state of {len(state['cuda'])} GPUs and this machine has "
             f"{torch.cuda.device_count()}: CUDA's random draws are not those of an uninterrupted run")


def to_device(value, device):
    """A nested state (dicts, lists) with its tensors on `device`."""
    if isinstance(value, dict):
        return {k: to_device(v, device) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(to_device(v, device) for v in value)
    return value.to(device) if isinstance(value, torch.Tensor) else value


def training_state(script, global_step, args, components, loop, device):
    """Everything the rest of the run depends on, as tensors and plain types: every component's state_dict()
    (agent, buffer, envs), the training loop's own variables, every global RNG and the device that computed it."""
    return {"script": script, "global_step": global_step, "args": asdict(args), "device": device_name(device),
            "torch_threads": torch.get_num_threads(), "rng": global_rng_state(device), "loop": loop,
            **{name: obj.state_dict() for name, obj in components.items()}}


def save_checkpoint(path, state):
    write_atomically(path, lambda f: torch.save(state, f), tensor_bytes(state))


def saved_step(path):
    """The global step of the checkpoint at `path` (memory-mapped: cheap even for a large buffer), or None when it
    cannot be read."""
    try:
        return int(torch.load(path, map_location="cpu", weights_only=True, mmap=True)["global_step"])
    except Exception:
        return None


def load_checkpoint(folder, args, script):
    """The checkpoint of a RunFolder, refused if another script wrote it or it was made with other flags."""
    path, run_dir, name = folder.checkpoint_file, folder.path, folder.checkpoint_file.name
    if not path.is_file():
        raise UsageError(f"--resume {run_dir}: no {name} there (the run had --checkpoint-frequency 0, "
                         "or stopped before its first checkpoint)")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, EOFError, RuntimeError, ValueError, pickle.UnpicklingError) as e:
        raise UsageError(f"--resume {run_dir}: {name} cannot be read ({e})") from None
    if not isinstance(ckpt, dict) or ckpt.get("script") != script:
        other = ckpt.get("script") if isinstance(ckpt, dict) else None
        raise UsageError(f"--resume {run_dir}: {name} was written by {other}, not {script}")
    same = {f.name for f in fields(args)} - {"resume", *FREE_ON_RESUME}
    changed = sorted(k for k in same if ckpt["args"].get(k) != getattr(args, k))
    if changed:
        raise UsageError(f"--resume {run_dir}: {name} was made with other values of {', '.join(changed)} "
                         "than its args.json")
    if ckpt["global_step"] > args.total_timesteps:
        raise UsageError(f"--resume {run_dir}: {name} is at step {ckpt['global_step']}, beyond "
                         f"--total-timesteps {args.total_timesteps}")
    return ckpt


def restore_training_state(ckpt, components, device):
    """Loads `ckpt` into the components (the envs replay to where they were); returns (global step, loop variables)."""
    for name, obj in components.items():
        obj.load_state_dict(ckpt[name])
    set_global_rng_state(ckpt["rng"], device)  # last: nothing after it may draw
    if ckpt["torch_threads"] != torch.get_num_threads():
        warn(f"the run used {ckpt['torch_threads']} torch threads and resumes with {torch.get_num_threads()}: on "
             "the CPU it will not match an uninterrupted run")
    # checkpoints from before the device was recorded were all made on the CPU
    made_on, resumed_on = ckpt.get("device", "cpu"), device_name(device)
    if made_on != resumed_on:
        warn(f"the run computed on {made_on} and resumes on {resumed_on}: floats round differently there, so it "
             "will not match an uninterrupted run")
    return ckpt["global_step"], to_device(ckpt["loop"], device)

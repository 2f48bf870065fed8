"""Sizes the machine cannot hold, refused in one line before anything is allocated or written: the replay buffer,
the critic ensemble with its optimizer state and a batch's activations, against the memory available where they
would live (the CPU's, within a cgroup limit if there is one, or the GPU's free memory). Each size is a lower
bound of what the run allocates (the large tensors alone), so a size that fits is never refused."""
import contextlib
from pathlib import Path

import numpy as np
import torch

from aeq_utils.checks import make_env_quietly
from aeq_utils.errors import UsageError

CGROUP_FILES = (("memory.max", "memory.current"),  # cgroup v2: "max" where there is no limit
                ("memory/memory.limit_in_bytes", "memory/memory.usage_in_bytes"))  # v1


def cpu_available(meminfo="/proc/meminfo", cgroup="/sys/fs/cgroup"):
    """Bytes the CPU side can still allocate: the kernel's MemAvailable, within the cgroup's limit less its usage
    where one is set; None where neither can be read (then nothing is refused)."""
    found = []
    with contextlib.suppress(OSError, ValueError, StopIteration):
        with open(meminfo) as f:
            found.append(next(int(line.split()[1]) * 1024 for line in f if line.startswith("MemAvailable:")))
    for limit, usage in CGROUP_FILES:
        with contextlib.suppress(OSError, ValueError):  # ValueError: "max", no limit
            found.append(int(Path(cgroup, limit).read_text()) - int(Path(cgroup, usage).read_text()))
    return min(found) if found else None


def footprint(args, obs_dim, act_dim, critic_class, buffer_class):
    """[(flag, what, bytes)] of the large allocations, in the order a run makes them, from the script's own
    CriticEnsemble and ReplayBuffer built on the meta device (shapes without memory)."""
    buffer = buffer_class(args.buffer_size, obs_dim, act_dim, device="meta")
    with torch.device("meta"):
        critic = critic_class(args.num_q, obs_dim, act_dim)
    # a tensor that is no view of another (the buffer's named fields are views of its one storage)
    buffer_bytes = sum(t.numel() * t.element_size() for t in vars(buffer).values()
                       if isinstance(t, torch.Tensor) and t._base is None)
    parameter = next(critic.parameters()).element_size()
    return [("buffer_size", "the replay buffer", buffer_bytes),
            # online and target parameters, their gradients and Adam's two moments
            ("num_q", "the critic ensemble with its target and Adam's state",
             5 * sum(p.numel() for p in critic.parameters()) * parameter),
            # the hidden layers' activations of every critic, kept for the backward pass
            ("batch_size", "one update's critic activations",
             args.num_q * args.batch_size * sum(critic.sizes["hidden_sizes"]) * parameter)]


def size(n):
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000:
            return f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} TB"


def check_fits(args, device, critic_class, buffer_class):
    """UsageError (exit 1) naming the first flag whose allocation, with those before it, exceeds the memory
    available on `device`; the classes: the script's CriticEnsemble and ReplayBuffer."""
    device = torch.device(device)
    if device.type == "cuda":
        available, where = torch.cuda.mem_get_info(device)[0], f"GPU ({torch.cuda.get_device_name(device)})"
    else:
        available, where = cpu_available(), "CPU"
    if available is None:
        return
    env = make_env_quietly(args.env_id)  # its warnings were shown by the flag checks already
    obs_dim, act_dim = int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape))
    env.close()
    total = 0
    for name, what, needed in footprint(args, obs_dim, act_dim, critic_class, buffer_class):
        total += needed
        if total > available:
            before = f", beside {size(total - needed)} for the sizes before it" if total > needed else ""
            raise UsageError(f"--{name.replace('_', '-')} {getattr(args, name)}: {what} needs {size(needed)}{before}, "
                             f"more than the {size(available)} available on the {where}")

# AEQ-TD3: TD3 whose critic target is the ensemble mean penalised by the critics' standard
# deviation, scaled by how familiar the replayed transition is (Gong et al., IJCAI-23, Algorithm 1).
import csv
import io
import json
import math
import os
import pickle
import random
import signal
import sys
import time
from dataclasses import asdict, dataclass, fields, replace
from typing import Literal, NamedTuple

import gymnasium as gym
import mujoco
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    run_name: str | None = None
    """the run's folder under runs/ (default: {env_id}__{exp_name}__{seed}__{unix time})"""
    seed: int = 1
    """seed of the experiment"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = True
    """if toggled, cuda will be used when available"""
    track: bool = False
    """if toggled, this experiment will be tracked with Weights and Biases"""
    wandb_project_name: str = "aeq"
    """the wandb's project name"""
    wandb_entity: str | None = None
    """the entity (team) of wandb's project"""
    capture_video: bool = False
    """whether to capture videos of the agent performances (check out `videos` folder)"""
    save_model: bool = False
    """whether to save the actor, the critics and the args into `runs/{run_name}`"""

    # Algorithm specific arguments
    env_id: str = "HalfCheetah-v5"
    """the id of the environment (continuous actions)"""
    total_timesteps: int = 2_000_000
    """total timesteps of the experiment"""
    learning_rate: float = 3e-4
    """the learning rate of the actor and critic optimizers"""
    buffer_size: int = 1_000_000
    """the replay memory buffer size"""
    gamma: float = 0.99
    """the discount factor gamma"""
    tau: float = 0.005
    """target smoothing coefficient"""
    batch_size: int = 256
    """the batch size of samples from the replay memory"""
    policy_noise: float = 0.2
    """the scale of the target policy smoothing noise"""
    exploration_noise: float = 0.1
    """the scale of the exploration noise"""
    learning_starts: int = 25_000
    """timestep to start learning (uniformly random actions before it)"""
    policy_frequency: int = 2
    """the frequency of the delayed actor and target updates"""
    noise_clip: float = 0.5
    """noise clip parameter of the target policy smoothing regularization"""
    num_q: int = 10
    """the number of critics N in the ensemble"""
    q_target: Literal["aeq", "nf", "rf", "min", "mean", "redq"] = "aeq"
    """the critics' target: aeq (Eq. 11), nf (Eq. 8), rf (random familiarity), min, mean, redq"""
    beta_b: float = 0.5
    """the base weight of the uncertainty penalty (beta_b, Eq. 8 and 11)"""
    beta_s: float = 0.5
    """the familiarity-scaled weight of the uncertainty penalty (beta_s, Eq. 11)"""
    num_min: int = 2
    """the size of the random critic subset of the `redq` target"""
    eval_frequency: int = 5000
    """evaluate the deterministic policy every this many environment steps"""
    eval_episodes: int = 10
    """the number of episodes of each evaluation"""

    # Instruments (Section 5.3-5.4); they never change the run they measure
    bias_eval_frequency: int = 0
    """measure the critics' estimation bias every this many steps into bias.csv (0: never; the paper: 50000)"""
    bias_eval_states: int = 1000
    """the number of replayed states whose true Q the bias measurement rolls out"""
    track_indices: tuple[int, ...] = ()
    """replay-buffer slots whose count and familiarity go into familiarity.csv (Fig. 4: 0 100000 ... 400000)"""
    track_frequency: int = 1000
    """write the tracked slots' counts every this many steps"""
    # Long runs
    checkpoint_frequency: int = 0
    """write `runs/{run_name}/checkpoint.pt` every this many environment steps and at the end (0: never)"""
    resume: str | None = None
    """continue the run in this folder from its checkpoint (other flags must match its args.json, except
    --total-timesteps, which may grow)"""


SCRIPT = "aeq_td3"
STD_TARGETS = ("aeq", "nf", "rf")  # targets that need the ensemble's standard deviation
LOG_EVERY = 100  # steps between TensorBoard writes (each one synchronises with the device)
MAX_SEED = 2**32 - 1 - 100
BIAS_HORIZON = 1000  # TD3's bias rollouts: until termination or this many steps (gamma^1000 < 5e-5)
BIAS_SEED_OFFSET = 200  # the measured states are drawn from a generator seeded with seed + this
CHECKPOINT, FINAL = "checkpoint.pt", "final.json"  # in the run folder; final.json marks a finished run
EXIT_REQUEUE = 75  # EX_TEMPFAIL: stopped by SIGTERM after writing a checkpoint; --resume continues the run
EXIT_SIGTERM = 143  # 128 + SIGTERM: stopped by SIGTERM without a checkpoint (--checkpoint-frequency 0)


class UsageError(Exception):
    """Bad input, reported as one line before training starts."""


def check_args(args: Args) -> None:
    for f in fields(args):
        value = getattr(args, f.name)
        if isinstance(value, float) and not math.isfinite(value):
            raise UsageError(f"--{f.name.replace('_', '-')} must be finite, got {value}")
    positive = ("total_timesteps", "buffer_size", "batch_size", "num_q", "num_min", "policy_frequency",
                "eval_frequency", "eval_episodes", "learning_rate", "tau", "bias_eval_states", "track_frequency")
    for name in positive:
        if getattr(args, name) <= 0:
            raise UsageError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    for name in ("policy_noise", "exploration_noise", "noise_clip", "learning_starts", "bias_eval_frequency",
                 "checkpoint_frequency"):
        if getattr(args, name) < 0:
            raise UsageError(f"--{name.replace('_', '-')} must not be negative, got {getattr(args, name)}")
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
    if args.eval_frequency > args.total_timesteps:
        raise UsageError(f"--eval-frequency {args.eval_frequency} exceeds --total-timesteps "
                         f"{args.total_timesteps}: the run would never be evaluated")
    if args.bias_eval_frequency > args.total_timesteps:
        raise UsageError(f"--bias-eval-frequency {args.bias_eval_frequency} exceeds --total-timesteps "
                         f"{args.total_timesteps}: the bias would never be measured")
    for index in args.track_indices:
        if not 0 <= index < args.buffer_size:
            raise UsageError(f"--track-indices {index} is not a slot of the buffer (0 .. --buffer-size - 1 = "
                             f"{args.buffer_size - 1})")
    if args.q_target in STD_TARGETS and args.num_q < 2:
        raise UsageError(f"--q-target {args.q_target} needs the critics' standard deviation: --num-q must be >= 2")
    if args.q_target == "redq" and args.num_min > args.num_q:
        raise UsageError(f"--num-min {args.num_min} is larger than the ensemble (--num-q {args.num_q})")
    if args.capture_video and args.checkpoint_frequency > 0:  # a resumed RecordVideo would restart its episode count
        raise UsageError("--capture-video cannot be checkpointed: drop it or --checkpoint-frequency")


def make_env(env_id, seed, capture_video=False, run_name=None):
    def thunk():
        if capture_video:
            os.environ.setdefault("MUJOCO_GL", "egl")  # MuJoCo renders offscreen on a headless machine
            env = gym.make(env_id, render_mode="rgb_array")
            env = gym.wrappers.RecordVideo(env, f"videos/{run_name}")
        else:
            env = gym.make(env_id)
        env = gym.wrappers.RecordEpisodeStatistics(env)
        env.action_space.seed(seed)
        return EpisodeRecorder(env)

    return thunk


# What restores a MuJoCo simulator to the state it had when an observation was taken. qpos and qvel alone are
# not enough: the constraint solver warm-starts from qacc_warmstart, and without it a restored Hopper or
# Walker2d misses the stored next observation in the last bits (up to 7e-14) on 3-8% of steps (tests check the
# restore reproduces it exactly). ACT covers models with activation dynamics (empty for the paper's tasks).
SIM_STATE = (mujoco.mjtState.mjSTATE_QPOS | mujoco.mjtState.mjSTATE_QVEL | mujoco.mjtState.mjSTATE_ACT
             | mujoco.mjtState.mjSTATE_WARMSTART)


def has_sim_state(env):
    u = env.unwrapped
    return isinstance(getattr(u, "model", None), mujoco.MjModel) and isinstance(getattr(u, "data", None), mujoco.MjData)


def sim_state_size(env):
    return mujoco.mj_stateSize(env.unwrapped.model, SIM_STATE)


def get_sim_state(env):
    """The simulator state behind env's current observation, as float64 (exact)."""
    u = env.unwrapped
    out = np.empty(sim_state_size(env))
    mujoco.mj_getState(u.model, u.data, out, SIM_STATE)
    return out


def set_sim_state(env, state):
    u = env.unwrapped
    mujoco.mj_setState(u.model, u.data, np.asarray(state, dtype=np.float64), SIM_STATE)
    # recompute the derived quantities, as MujocoEnv.set_state does. (Ant and Humanoid still differ in the
    # first step's reward: gymnasium reads the body positions of the last substep's mj_forward before stepping,
    # which this recomputes at the state itself; the next observation is exact.)
    mujoco.mj_forward(u.model, u.data)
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


class Actor(nn.Module):
    def __init__(self, obs_dim, act_dim, action_low, action_high):
        super().__init__()
        self.fc1 = nn.Linear(obs_dim, 256)
        self.fc2 = nn.Linear(256, 256)
        self.fc_mu = nn.Linear(256, act_dim)
        low = torch.as_tensor(action_low, dtype=torch.float32)
        high = torch.as_tensor(action_high, dtype=torch.float32)
        self.register_buffer("action_scale", (high - low) / 2.0)
        self.register_buffer("action_bias", (high + low) / 2.0)

    def forward(self, x):
        x = F.relu(self.fc1(x))
        x = F.relu(self.fc2(x))
        return torch.tanh(self.fc_mu(x)) * self.action_scale + self.action_bias


def relu_backward_(grad, out):
    """ReLU's backward in place: zero `grad` where the ReLU's output `out` is 0 (autograd's rule, no new tensor)."""
    return torch.ops.aten.threshold_backward(grad, out, 0, grad_input=grad)


def add_relu_(z, bias):
    """relu(z + bias), in place in z: one pass on a CPU (aten's fused _add_relu_ has only a CPU kernel)."""
    if z.device.type == "cpu":
        return torch.ops.aten._add_relu_(z, bias)
    return z.add_(bias).relu_()


class EnsembleMLP(torch.autograd.Function):
    """relu(x W1 + b1) -> relu(. W2 + b2) -> . W3 + b3 for N critics at once, x = [obs, actions]: [B, in] -> [N, B, 1].

    The backward is autograd's chain rule written out, with fewer passes over the [N, B, hidden] activations,
    which take half the step's time on a CPU (benchmarks/speed.py): bias and ReLU in one in-place pass, ReLU's
    backward overwriting its gradient, the last layer's input gradient a broadcast product instead of a K = 1
    matmul, and no gradient for `obs` or the weights unless asked for.
    """

    @staticmethod
    def forward(ctx, obs, actions, w1, b1, w2, b2, w3, b3):
        x = torch.cat([obs, actions], dim=-1).expand(w1.shape[0], -1, -1)  # [N, B, in], a view: no copy per critic
        h1 = add_relu_(torch.bmm(x, w1), b1)  # the same values as relu(x W1 + b1)
        h2 = add_relu_(torch.bmm(h1, w2), b2)
        ctx.save_for_backward(x, w1, h1, w2, h2, w3)
        ctx.obs_dim = obs.shape[-1]
        return torch.baddbmm(b3, h2, w3)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_q):
        x, w1, h1, w2, h2, w3 = ctx.saved_tensors
        need = ctx.needs_input_grad
        grads = [None] * 8
        if need[6]:
            grads[6] = torch.bmm(h2.transpose(1, 2), grad_q)
        if need[7]:
            grads[7] = grad_q.sum(dim=1, keepdim=True)
        if not any(need[:6]):
            return tuple(grads)
        grad_z2 = relu_backward_(grad_q * w3.transpose(1, 2), h2)  # dL/d(h1 W2 + b2), [N, B, hidden]
        if need[4]:
            grads[4] = torch.bmm(h1.transpose(1, 2), grad_z2)
        if need[5]:
            grads[5] = grad_z2.sum(dim=1, keepdim=True)
        if not any(need[:4]):
            return tuple(grads)
        grad_z1 = relu_backward_(torch.bmm(grad_z2, w2.transpose(1, 2)), h1)  # dL/d(x W1 + b1)
        if need[2]:
            grads[2] = torch.bmm(x.transpose(1, 2), grad_z1)
        if need[3]:
            grads[3] = grad_z1.sum(dim=1, keepdim=True)
        # the inputs are shared by all critics, so their gradient sums over N; only the parts asked for
        # (the actor's update needs the actions' alone)
        d = ctx.obs_dim
        if need[0]:
            grads[0] = torch.bmm(grad_z1, w1[:, :d].transpose(1, 2)).sum(dim=0)
        if need[1]:
            grads[1] = torch.bmm(grad_z1, w1[:, d:].transpose(1, 2)).sum(dim=0)
        return tuple(grads)


class CriticEnsemble(nn.Module):
    """N independent 256-256 Q-networks with stacked parameters, evaluated with batched matmuls.

    forward(obs, actions) returns [B, N]: column i is critic i's Q(s, a). Layer k of critic i is
    `weights[k][i]` ([in, out]) and `biases[k][i]` ([1, out]).
    """

    def __init__(self, num_q, obs_dim, act_dim, hidden=256):
        super().__init__()
        sizes = [obs_dim + act_dim, hidden, hidden, 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            # nn.Linear's default init, U(-1/sqrt(fan_in), 1/sqrt(fan_in)), drawn separately per critic
            bound = 1.0 / math.sqrt(fan_in)
            self.weights.append(nn.Parameter(torch.empty(num_q, fan_in, fan_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(num_q, 1, fan_out).uniform_(-bound, bound)))

    def forward(self, obs, actions):
        (w1, w2, w3), (b1, b2, b3) = self.weights, self.biases
        return EnsembleMLP.apply(obs, actions, w1, b1, w2, b2, w3, b3).squeeze(-1).T  # [N, B, 1] -> [B, N]


class Batch(NamedTuple):
    obs: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    next_obs: torch.Tensor
    dones: torch.Tensor
    familiarity: torch.Tensor
    indices: torch.Tensor


class ReplayBuffer:
    """FIFO replay with a replay count per slot and Eq. 10 familiarity, stored on `device`.

    `counts[i]` is how often slot i's transition has been drawn; `max_count` (a 0-dim tensor, so reading
    it costs no device sync) is the largest count any transition ever reached, evicted ones included.
    With `sim_state_dim` > 0 it also keeps, on the CPU, the simulator state of each transition's s (the
    bias measurement restores it); `num_added` counts every add() (slot i holds add number i + k * capacity).
    """

    def __init__(self, capacity, obs_dim, act_dim, device="cpu", sim_state_dim=0):
        self.capacity, self.device = capacity, torch.device(device)
        # one row per transition, so sample() gathers a drawn transition in one contiguous read
        self.fields = [obs_dim, act_dim, 1, obs_dim, 1]
        self.storage = torch.zeros(capacity, sum(self.fields), device=self.device)
        self.obs, self.actions, self.rewards, self.next_obs, self.dones = self.storage.split(self.fields, dim=1)
        self.counts = torch.zeros(capacity, dtype=torch.int64, device=self.device)
        self.max_count = torch.zeros((), dtype=torch.int64, device=self.device)
        self.sim_states = np.zeros((capacity, sim_state_dim)) if sim_state_dim else None
        self.ptr, self.size, self.num_added = 0, 0, 0

    def __len__(self):
        return self.size

    def add(self, obs, action, reward, next_obs, terminated, sim_state=None):
        i = self.ptr
        row = np.concatenate([np.ravel(obs), np.ravel(action), [reward], np.ravel(next_obs), [float(terminated)]])
        self.storage[i] = torch.as_tensor(row, dtype=torch.float32)  # one host-to-device copy
        self.counts[i] = 0  # a new transition has never been replayed
        if self.sim_states is not None:
            self.sim_states[i] = sim_state
        self.ptr = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        self.num_added += 1

    def sample(self, batch_size):
        idx = torch.randint(self.size, (batch_size,), device=self.device)
        # Eq. 10: every draw counts, so a row drawn twice in this batch gains 2 (index_add_, not counts[idx] += 1)
        self.counts.index_add_(0, idx, torch.ones_like(idx))
        count = self.counts[idx]
        # only the drawn rows changed, so the historical maximum is updated in O(batch)
        self.max_count = torch.maximum(self.max_count, count.max())
        familiarity = (count - 1).float() / self.max_count  # Eq. 10, after the increment: 0 on the first draw
        obs, actions, rewards, next_obs, dones = self.storage[idx].split(self.fields, dim=1)
        return Batch(obs, actions, rewards.squeeze(1), next_obs, dones.squeeze(1), familiarity, idx)

    def sample_uncounted(self, n, generator):
        """n stored slots drawn uniformly (with replacement, as sample()) from `generator`, a CPU
        torch.Generator, with their observations and simulator states. A measurement, not a replay: no
        count, no c_max and no global random state changes.

        Returns (indices [n] on the CPU, obs [n, obs_dim] on `device`, sim_states [n, dim] float64 or None).
        """
        idx = torch.randint(self.size, (n,), generator=generator)
        sim_states = None if self.sim_states is None else self.sim_states[idx.numpy()]
        return idx, self.obs[idx.to(self.device)], sim_states

    def slots(self, indices):
        """For each slot in `indices` (a CPU int64 tensor): the add number of the transition now in it (-1 if
        never filled) and its replay count, with the current c_max. Changes nothing."""
        added = torch.full_like(indices, -1)
        filled = indices < self.num_added
        # the latest add k < num_added with k = index (mod capacity)
        added[filled] = indices[filled] + (self.num_added - 1 - indices[filled]) // self.capacity * self.capacity
        return added, self.counts[indices.to(self.device)].cpu(), int(self.max_count)
    def state_dict(self):
        # only the filled rows (copied: torch.save of a slice would write the whole storage)
        return {"rows": self.storage[: self.size].to("cpu", copy=True),
                "counts": self.counts[: self.size].to("cpu", copy=True),
                "max_count": self.max_count.to("cpu", copy=True), "ptr": self.ptr, "size": self.size,
                "num_added": self.num_added,
                "sim_states": None if self.sim_states is None else torch.from_numpy(self.sim_states[: self.size].copy())}

    def load_state_dict(self, state):
        size = state["size"]
        if size > self.capacity or state["rows"].shape != (size, self.storage.shape[1]):
            raise ValueError(f"a buffer of {tuple(state['rows'].shape)} rows does not fit {tuple(self.storage.shape)}")
        if (state["sim_states"] is None) != (self.sim_states is None):
            raise ValueError("the checkpoint's buffer and this one disagree on storing simulator states")
        self.storage[:size] = state["rows"]  # in place: obs, actions, ... are views of storage
        self.counts[:size] = state["counts"]
        self.max_count = state["max_count"].to(self.device)
        if self.sim_states is not None:
            self.sim_states[:size] = state["sim_states"].numpy()
        self.ptr, self.size, self.num_added = state["ptr"], size, state["num_added"]


def ensemble_target(next_q, familiarity, mode, beta_b, beta_s, num_min=2):
    """The bracket of Eq. 11 for each row: the ensemble's value of s', before reward, discount and done.

    next_q: [B, N] target critics at (s', a'); familiarity: [B] or [B, 1]. Returns [B].
    """
    if mode == "min":
        return next_q.min(dim=1).values
    if mode == "mean":
        return next_q.mean(dim=1)
    if mode == "redq":  # REDQ: min over a random subset, drawn anew at every update
        subset = torch.randperm(next_q.shape[1], device=next_q.device)[:num_min]
        return next_q[:, subset].min(dim=1).values
    q_mean = next_q.mean(dim=1)  # Eq. 6
    sigma = next_q.std(dim=1, correction=1)  # Eq. 7, the N-1 sample standard deviation
    if mode == "nf":
        return q_mean - beta_b * sigma  # Eq. 8
    if mode == "aeq":
        familiarity = familiarity.reshape(-1)
    elif mode == "rf":
        # Table 3's RF ablation: F ~ U(0, 1] per row inside Eq. 11. (The authors' rand_beta flag instead
        # replaced the whole weight by U{0, .01, ..., .99}; we keep beta_b + beta_s * F as in the paper.)
        familiarity = 1.0 - torch.rand_like(q_mean)
    else:
        raise ValueError(f"unknown target mode {mode!r}")
    return q_mean - (beta_b + beta_s * familiarity) * sigma  # Eq. 11


class AEQTD3:
    """Actor, critic ensemble, their targets and optimizers; each update is a function of a batch."""

    def __init__(self, args: Args, obs_dim, act_dim, action_low, action_high, device):
        self.args = args
        self.actor = Actor(obs_dim, act_dim, action_low, action_high).to(device)
        self.qf = CriticEnsemble(args.num_q, obs_dim, act_dim).to(device)
        self.actor_target = Actor(obs_dim, act_dim, action_low, action_high).to(device)
        self.qf_target = CriticEnsemble(args.num_q, obs_dim, act_dim).to(device)
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.qf_target.load_state_dict(self.qf.state_dict())
        # Adam is elementwise, so one optimizer over the stacked parameters equals one Adam per critic
        self.q_optimizer = torch.optim.Adam(self.qf.parameters(), lr=args.learning_rate, fused=True)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=args.learning_rate, fused=True)
        self.online_params = [*self.qf.parameters(), *self.actor.parameters()]
        self.target_params = [*self.qf_target.parameters(), *self.actor_target.parameters()]
        self.action_low = torch.as_tensor(action_low, dtype=torch.float32, device=device)
        self.action_high = torch.as_tensor(action_high, dtype=torch.float32, device=device)

    STATE = ("actor", "qf", "actor_target", "qf_target", "q_optimizer", "actor_optimizer")

    def state_dict(self):
        return {name: getattr(self, name).state_dict() for name in self.STATE}

    def load_state_dict(self, state):
        for name in self.STATE:  # in place: online_params and target_params keep pointing at the live tensors
            getattr(self, name).load_state_dict(state[name])

    def update_critics(self, data: Batch):
        args = self.args
        with torch.no_grad():
            # TD3's target policy smoothing, the noise scaled by the action range as in CleanRL (the authors'
            # is unscaled: the same for actions in [-1, 1])
            noise = (torch.randn_like(data.actions) * args.policy_noise).clamp(-args.noise_clip, args.noise_clip)
            next_actions = self.actor_target(data.next_obs) + noise * self.actor_target.action_scale
            next_actions = next_actions.clamp(self.action_low, self.action_high)
            next_q = self.qf_target(data.next_obs, next_actions)  # [B, N]
            target_value = ensemble_target(next_q, data.familiarity, args.q_target, args.beta_b, args.beta_s,
                                           args.num_min)
            # Eq. 11; dones are terminations only, so truncated episodes bootstrap
            next_q_value = data.rewards + args.gamma * (1.0 - data.dones) * target_value
        q_values = self.qf(data.obs, data.actions)  # [B, N]
        # each critic's own MSE, summed: critic i's gradient is what it would get alone (the authors average
        # over critics instead, a 1/N scale that Adam all but cancels)
        qf_loss = (q_values - next_q_value[:, None]).pow(2).mean(dim=0).sum()
        self.q_optimizer.zero_grad(set_to_none=True)
        qf_loss.backward()
        self.q_optimizer.step()
        ensemble_mean = next_q.mean(dim=1)
        return {
            "losses/qf_loss": qf_loss.detach(),
            "losses/qf_values": q_values.detach().mean(),
            "aeq/ensemble_mean_q": ensemble_mean.mean(),
            "aeq/uncertainty": next_q.std(dim=1).mean() if args.num_q > 1 else next_q.new_zeros(()),
            "aeq/familiarity": data.familiarity.mean(),
            # Qbar minus the target value: (beta_b + beta_s F) sigma for aeq (Fig. 5), the mean-min gap for min
            "aeq/penalty": (ensemble_mean - target_value).mean(),
        }

    def update_actor(self, data: Batch):
        self.qf.requires_grad_(False)  # the actor's backward pass needs no critic weight gradients
        actor_loss = -self.qf(data.obs, self.actor(data.obs)).mean()  # Eq. 14: the mean of all N critics
        self.qf.requires_grad_(True)
        self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_optimizer.step()
        return actor_loss.detach()

    @torch.no_grad()
    def update_targets(self):
        # one fused lerp over all critic and actor tensors: target <- tau * online + (1 - tau) * target
        torch._foreach_lerp_(self.target_params, self.online_params, self.args.tau)


def step_env(env, obs, action, rb):
    """Steps `env`, stores the transition, and resets at an episode's end.

    Returns the observation to act on next and RecordEpisodeStatistics' info of a finished episode (or None).
    """
    sim_state = None if rb.sim_states is None else get_sim_state(env)  # the state of obs itself, before the step
    next_obs, reward, terminated, truncated, info = env.step(action)
    # Gymnasium 1.x: bootstrap through truncation (done = terminated), and next_obs is always this episode's
    # own last observation, so no stored transition crosses an episode boundary
    rb.add(obs, action, reward, next_obs, terminated, sim_state)
    if terminated or truncated:
        next_obs, _ = env.reset()
        return next_obs, info["episode"]
    return next_obs, None


@torch.no_grad()
def evaluate(actor, env, episodes, device):
    """Returns the undiscounted returns and lengths of `episodes` deterministic episodes."""
    returns, lengths = [], []
    for _ in range(episodes):
        obs, _ = env.reset()
        done, ret, length = False, 0.0, 0
        while not done:
            action = actor(torch.as_tensor(obs, dtype=torch.float32, device=device)[None])[0]
            obs, reward, terminated, truncated, _ = env.step(action.cpu().numpy())
            ret, length, done = ret + float(reward), length + 1, terminated or truncated
        returns.append(ret)
        lengths.append(length)
    return np.array(returns), np.array(lengths)


@torch.no_grad()
def discounted_returns(sims, policy, obs, gamma, horizon):
    """Rolls the simulators `sims` (unwrapped envs: no time limit) out in lockstep from their current states,
    one batched `policy` call per step for all of them, each until it terminates or `horizon` steps.

    obs: [n, obs_dim] tensor of their current observations, on the policy's device. Returns the n discounted
    returns sum_t gamma^t r_t (float64).
    """
    returns = np.zeros(len(sims))
    active = np.arange(len(sims))  # the simulators still running, in order
    discount = 1.0
    for _ in range(horizon):
        actions = policy(obs).cpu().numpy()
        alive, next_obs = [], []
        for j, i in enumerate(active):
            o, reward, terminated, truncated, _ = sims[i].step(actions[j])
            returns[i] += discount * float(reward)
            if not (terminated or truncated):  # an unwrapped MuJoCo env never truncates
                alive.append(j)
                next_obs.append(o)
        discount *= gamma
        if not alive:
            break
        active = active[alive]
        obs = torch.as_tensor(np.stack(next_obs), dtype=torch.float32, device=obs.device)
    return returns


def bias_statistics(q, returns):
    """The bias.csv row (without the step) from each state's Q estimate and Monte-Carlo return."""
    bias = q - returns
    normalized = bias / np.maximum(np.abs(returns), 10.0)  # REDQ's normalisation, per state
    # population standard deviations over the measured states, as REDQ's logger reports them
    return {"q_mean": q.mean(), "mc_return_mean": returns.mean(), "bias_mean": bias.mean(), "bias_std": bias.std(),
            "normalized_bias_mean": normalized.mean(), "normalized_bias_std": normalized.std()}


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


BIAS_COLUMNS = ("global_step", "q_mean", "mc_return_mean", "bias_mean", "bias_std", "normalized_bias_mean",
                "normalized_bias_std")


class BiasMeter:
    """The critics' estimation bias (Section 5.4, Figs. 6-7) in TD3's setting, into bias.csv and TensorBoard.

    States s drawn uniformly from the replay buffer (not counted as replays) are restored exactly in the
    meter's own simulators; from each, the current deterministic policy acts until termination or `horizon`
    steps, and the discounted return is the true Q(s, pi(s)) (the critics bootstrap through truncation, so the
    time limit is ignored). bias = the ensemble mean Q(s, pi(s)) - that return. (The authors' code restores the
    state stored after the step, that of s', while it evaluates Q at s, and draws with its counting sample().)
    Its random state is its own generator, so measuring never changes the run it measures.
    """

    def __init__(self, env_id, num_states, gamma, seed, path, horizon=BIAS_HORIZON):
        self.envs = [gym.make(env_id) for _ in range(num_states)]  # made once, never the training or eval envs
        self.sims = [env.unwrapped for env in self.envs]
        self.num_states, self.gamma, self.horizon = num_states, gamma, horizon
        self.generator = torch.Generator().manual_seed(seed)
        self.measurements, self.last = 0, (None, {})  # the last (global_step, statistics)
        self.log = CsvLog(path, BIAS_COLUMNS)

    @torch.no_grad()
    def measure(self, actor, qf, rb):
        """Returns each measured state's ensemble mean Q(s, pi(s)) and its discounted return (numpy [M])."""
        _, obs, sim_states = rb.sample_uncounted(self.num_states, self.generator)
        for sim, state in zip(self.sims, sim_states):
            set_sim_state(sim, state)
        q = qf(obs, actor(obs)).mean(dim=1).double().cpu().numpy()
        return q, discounted_returns(self.sims, actor, obs, self.gamma, self.horizon)

    def record(self, global_step, agent, rb, writer):
        stats = bias_statistics(*self.measure(agent.actor, agent.qf, rb))
        self.log.write([[global_step, *stats.values()]])
        for name, value in stats.items():
            writer.add_scalar(f"bias/{name}", value, global_step)
        self.measurements, self.last = self.measurements + 1, (global_step, stats)
        return stats

    def scalars_at(self, global_step):
        """The TensorBoard scalars of the measurement at `global_step`, if the last one was there."""
        step, stats = self.last
        return {f"bias/{name}": value for name, value in stats.items()} if step == global_step else {}

    def state_dict(self):
        return {"generator": self.generator.get_state(), "measurements": self.measurements,
                "last_step": self.last[0], "last_stats": {k: float(v) for k, v in self.last[1].items()}}

    def load_state_dict(self, state):
        self.generator.set_state(state["generator"])
        self.measurements, self.last = state["measurements"], (state["last_step"], state["last_stats"])

    def close(self):
        self.log.close()
        for env in self.envs:
            env.close()


FAMILIARITY_COLUMNS = ("global_step", "index", "transition", "count", "familiarity")


class FamiliarityTracker:
    """Fig. 4 in a real run: the replay count and familiarity of chosen buffer slots, into familiarity.csv.

    A row per filled tracked slot: `transition` is the add number of the transition now in it (index +
    k * capacity), so a slot refilled after eviction shows a new value and its count restarts from 0.
    `familiarity` is Eq. 10 as the buffer defines it now, (count - 1) / c_max, and 0 while count is 0: the first
    draw gives F = 0 whatever c_max is (Fig. 4's curves start there), and `count` tells "never drawn" from
    "drawn once". Reading it changes nothing.
    """

    def __init__(self, indices, path):
        self.indices = torch.tensor(sorted(set(indices)), dtype=torch.int64)
        self.log = CsvLog(path, FAMILIARITY_COLUMNS)

    def record(self, global_step, rb):
        added, counts, c_max = rb.slots(self.indices)
        self.log.write([[global_step, index, k, c, (c - 1) / c_max if c >= 1 else 0.0]
                        for index, k, c in zip(self.indices.tolist(), added.tolist(), counts.tolist()) if k >= 0])

    def close(self):
        self.log.close()


def log_familiarity_distribution(writer, familiarity, global_step):
    """The sampled batch's F: a histogram and its 10/50/90th percentiles (theory/: near 1/H_C in a full buffer)."""
    writer.add_histogram("aeq/familiarity_batch", familiarity, global_step)
    levels = torch.tensor([0.1, 0.5, 0.9], device=familiarity.device)
    for level, value in zip((10, 50, 90), torch.quantile(familiarity.float(), levels).tolist()):
        writer.add_scalar(f"aeq/familiarity_p{level}", value, global_step)


class TrainingDiverged(Exception):
    pass


def stop_if_diverged(nonfinite, global_step, run_dir):
    """Reads the device-side flag set by any NaN or inf loss (one host sync)."""
    if nonfinite.item():
        raise TrainingDiverged(f"training diverged by step {global_step}: a critic or actor loss is NaN or inf "
                               f"(the logs so far are in {run_dir})")


class Preempted(Exception):
    """SIGTERM (what Slurm sends before a preemption or at the time limit) stopped the run after a whole step."""

    def __init__(self, step, run_dir, checkpointed):
        self.exit_code = EXIT_REQUEUE if checkpointed else EXIT_SIGTERM
        super().__init__(f"preempted (SIGTERM) after step {step}: checkpoint written; continue with --resume {run_dir}"
                         if checkpointed else f"terminated (SIGTERM) after step {step}, no checkpoint "
                         f"(--checkpoint-frequency 0); the logs and evaluations.csv written so far are kept")


class Sigterm:
    """Set by the SIGTERM handler main() installs; the training loop stops after the step it is in."""
    received = False

    @classmethod
    def handle(cls, signum, frame):
        cls.received = True


def checkpoint_due(step, args, stopping):
    k = args.checkpoint_frequency
    return k > 0 and (step % k == 0 or step == args.total_timesteps or stopping)


def write_atomically(path, write):
    """write(f) into a temporary file, fsync, rename over `path`: a kill at any instant leaves the old file whole."""
    tmp = f"{path}.tmp"
    with open(tmp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    dir_fd = os.open(os.path.dirname(path) or ".", os.O_RDONLY)
    try:
        os.fsync(dir_fd)  # the rename itself survives a crash
    finally:
        os.close(dir_fd)


def write_json(path, obj):
    write_atomically(path, lambda f: f.write(json.dumps(obj, indent=1).encode()))


def global_rng_state():
    np_state = np.random.get_state(legacy=False)
    np_state["state"]["key"] = np_state["state"]["key"].tolist()  # plain ints, for torch.load(weights_only=True)
    return {"python": random.getstate(), "numpy": np_state, "torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []}


def set_global_rng_state(state):
    random.setstate(state["python"])
    np_state = state["numpy"]
    np.random.set_state({**np_state, "state": {**np_state["state"],
                                               "key": np.array(np_state["state"]["key"], dtype=np.uint32)}})
    torch.set_rng_state(state["torch"])
    if state["cuda"] and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])


def training_state(global_step, args, components, loop):
    """Everything the rest of the run depends on, as tensors and plain types: every component's state_dict()
    (agent, buffer, envs), the training loop's own variables and every global RNG."""
    return {"script": SCRIPT, "global_step": global_step, "args": asdict(args),
            "torch_threads": torch.get_num_threads(), "rng": global_rng_state(), "loop": loop,
            **{name: obj.state_dict() for name, obj in components.items()}}


def save_checkpoint(path, state):
    write_atomically(path, lambda f: torch.save(state, f))


def load_checkpoint(run_dir, args):
    """The run's checkpoint, refused if another script wrote it or it was made with other flags."""
    path = os.path.join(run_dir, CHECKPOINT)
    if not os.path.isfile(path):
        raise UsageError(f"--resume {run_dir}: no {CHECKPOINT} there (the run had --checkpoint-frequency 0, "
                         "or stopped before its first checkpoint)")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, EOFError, RuntimeError, ValueError, pickle.UnpicklingError) as e:
        raise UsageError(f"--resume {run_dir}: {CHECKPOINT} cannot be read ({e})") from None
    if not isinstance(ckpt, dict) or ckpt.get("script") != SCRIPT:
        other = ckpt.get("script") if isinstance(ckpt, dict) else None
        raise UsageError(f"--resume {run_dir}: {CHECKPOINT} was written by {other}, not {SCRIPT}")
    same = {f.name for f in fields(Args)} - {"total_timesteps", "resume"}
    changed = sorted(k for k in same if ckpt["args"].get(k) != getattr(args, k))
    if changed:
        raise UsageError(f"--resume {run_dir}: {CHECKPOINT} was made with other values of {', '.join(changed)} "
                         "than its args.json")
    if ckpt["global_step"] > args.total_timesteps:
        raise UsageError(f"--resume {run_dir}: {CHECKPOINT} is at step {ckpt['global_step']}, beyond "
                         f"--total-timesteps {args.total_timesteps}")
    return ckpt


def restore_training_state(ckpt, components, device):
    """Loads `ckpt` into the components (the envs replay to where they were); returns (global step, loop variables)."""
    for name, obj in components.items():
        obj.load_state_dict(ckpt[name])
    set_global_rng_state(ckpt["rng"])  # last: nothing after it may draw
    if ckpt["torch_threads"] != torch.get_num_threads():
        print(f"warning: the run used {ckpt['torch_threads']} torch threads and resumes with "
              f"{torch.get_num_threads()}: on the CPU it will not match an uninterrupted run", file=sys.stderr)
    loop = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in ckpt["loop"].items()}
    return ckpt["global_step"], loop


def resume_args(args: Args, argv) -> Args:
    """The resumed run's Args: its args.json under the command line's flags, refused where they contradict it
    (only --total-timesteps may change, and only grow; --run-name may be given if it names the folder)."""
    run_dir = args.resume
    path = os.path.join(run_dir, "args.json")
    if not os.path.isfile(path):
        raise UsageError(f"--resume {run_dir}: no args.json there (not a run folder)")
    with open(path) as f:
        saved = json.load(f)
    if saved.get("script") != SCRIPT:
        raise UsageError(f"--resume {run_dir}: the run was made by {saved.get('script')}, not {SCRIPT}")
    try:
        # JSON turns tuples (--track-indices) into lists
        saved_args = Args(**{k: tuple(v) if isinstance(v, list) else v for k, v in saved["args"].items()})
    except TypeError as e:
        raise UsageError(f"--resume {run_dir}: its args.json does not fit {SCRIPT}'s flags ({e})") from None
    given = tyro.cli(Args, default=replace(saved_args, resume=run_dir), args=argv)  # absent flags keep saved values
    for f in fields(Args):
        old, new = getattr(saved_args, f.name), getattr(given, f.name)
        if f.name == "resume" or new == old or (f.name == "total_timesteps" and new > old):
            continue
        if f.name == "run_name" and new == os.path.basename(os.path.normpath(run_dir)):
            given.run_name = old
            continue
        raise UsageError(f"--{f.name.replace('_', '-')} {new} contradicts the run's {old} (in {path}); a resumed run "
                         "keeps its flags, except --total-timesteps, which may grow")
    return given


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


def keep_rows_through(path, step):
    """Rewrites the CSV at `path` (if any) without its rows after global step `step`, which a resume recomputes."""
    if not os.path.exists(path):
        return
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    text = io.StringIO()
    # a row cut short by the kill has fewer fields than the header: drop it too
    csv.writer(text).writerows([rows[0], *(r for r in rows[1:] if len(r) == len(rows[0]) and int(r[0]) <= step)])
    write_atomically(path, lambda f: f.write(text.getvalue().encode()))


def remove_if_present(*paths):
    for path in paths:
        if os.path.exists(path):
            os.remove(path)


def train(args: Args):
    run_name = args.run_name or f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir, ckpt = f"runs/{run_name}", None
    if args.resume is not None:
        run_dir, run_name = args.resume, os.path.basename(os.path.normpath(args.resume))
        ckpt = load_checkpoint(run_dir, args)
    elif os.path.exists(run_dir):  # never write into another run's logs
        raise UsageError(f"{run_dir} already exists: choose another --run-name" if args.run_name else
                         f"{run_dir} already exists: a run with this env, name and seed started this second")
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")

    try:
        env = make_env(args.env_id, args.seed, args.capture_video, run_name)()
        eval_env = make_env(args.env_id, args.seed + 100)()
    except (gym.error.Error, ImportError) as e:  # ImportError: an id "module:Env" naming a missing module
        raise UsageError(f"--env-id {args.env_id}: {e}") from None
    if not isinstance(env.action_space, gym.spaces.Box):
        raise UsageError(f"--env-id {args.env_id} has {type(env.action_space).__name__} actions; AEQ-TD3 needs "
                         "continuous (Box) actions")
    if not isinstance(env.observation_space, gym.spaces.Box):
        raise UsageError(f"--env-id {args.env_id} has {type(env.observation_space).__name__} observations; "
                         "AEQ-TD3 needs flat (Box) observations")
    if args.bias_eval_frequency and not has_sim_state(env):
        raise UsageError(f"--bias-eval-frequency needs a MuJoCo env (it restores simulator states); --env-id "
                         f"{args.env_id} has none")
    if args.track:
        try:
            import wandb
        except ImportError:
            raise UsageError("--track needs wandb: pip install wandb") from None
        wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, sync_tensorboard=True,
                   config=vars(args), name=run_name, monitor_gym=True, save_code=True)

    obs_dim = int(np.prod(env.observation_space.shape))
    act_dim = int(np.prod(env.action_space.shape))
    agent = AEQTD3(args, obs_dim, act_dim, env.action_space.low, env.action_space.high, device)
    rb = ReplayBuffer(args.buffer_size, obs_dim, act_dim, device,
                      sim_state_dim=sim_state_size(env) if args.bias_eval_frequency else 0)
    components = {"agent": agent, "rb": rb, "env": env, "eval_env": eval_env}  # what a checkpoint saves and restores
    os.makedirs(run_dir, exist_ok=True)
    if ckpt is not None:  # the instruments append to their CSVs: first drop what came after the checkpoint
        keep_rows_through(f"{run_dir}/bias.csv", ckpt["global_step"])
        keep_rows_through(f"{run_dir}/familiarity.csv", ckpt["global_step"])
    bias_meter = tracker = None
    if args.bias_eval_frequency:
        bias_meter = components["bias_meter"] = BiasMeter(args.env_id, args.bias_eval_states, args.gamma,
                                                          args.seed + BIAS_SEED_OFFSET, f"{run_dir}/bias.csv")
    if args.track_indices:
        tracker = FamiliarityTracker(args.track_indices, f"{run_dir}/familiarity.csv")

    obs, _ = env.reset(seed=args.seed)
    eval_env.reset(seed=args.seed + 100)
    nonfinite = torch.zeros((), dtype=torch.bool, device=device)  # set on device, read only when logging or evaluating
    stats, actor_loss, eval_rows, start_step, wall_time = {}, None, [], 0, 0.0
    if ckpt is not None:
        start_step, loop = restore_training_state(ckpt, components, device)
        obs, eval_rows, nonfinite = loop["obs"].cpu().numpy(), loop["evaluations"], loop["nonfinite"]
        actor_loss, wall_time = loop["actor_loss"], loop["wall_time_s"]
        remove_if_present(f"{run_dir}/{FINAL}", f"{run_dir}/{CHECKPOINT}.tmp")
        relog = {"eval/return_mean": eval_rows[-1][1]} if eval_rows and eval_rows[-1][0] == start_step else {}
        if bias_meter is not None:
            relog.update(bias_meter.scalars_at(start_step))
        writer = resume_tensorboard(run_dir, start_step, relog)
    else:
        writer = SummaryWriter(run_dir)
        writer.add_text("hyperparameters",
                        "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()))
    # what scripts/report.py and a resume read back (a resume may have raised --total-timesteps)
    write_json(f"{run_dir}/args.json", {"script": SCRIPT, "args": asdict(replace(args, resume=None))})
    eval_file, eval_csv = open_evaluations(run_dir, eval_rows)

    start_time = time.time() - wall_time
    progress = tqdm(range(start_step, args.total_timesteps), initial=start_step, total=args.total_timesteps,
                    disable=not sys.stdout.isatty(), mininterval=1.0)
    try:
        for global_step in progress:
            if global_step < args.learning_starts:
                action = env.action_space.sample()
            else:
                with torch.no_grad():
                    action = agent.actor(torch.as_tensor(obs, dtype=torch.float32, device=device)[None])[0]
                    action += torch.randn_like(action) * agent.actor.action_scale * args.exploration_noise
                    action = action.clamp(agent.action_low, agent.action_high).cpu().numpy()
            obs, episode = step_env(env, obs, action, rb)
            if episode is not None:
                writer.add_scalar("charts/episodic_return", episode["r"], global_step)
                writer.add_scalar("charts/episodic_length", episode["l"], global_step)
                progress.set_postfix(episodic_return=f"{float(episode['r']):.1f}", refresh=False)

            if global_step >= args.learning_starts:
                data = rb.sample(args.batch_size)
                stats = agent.update_critics(data)
                nonfinite |= ~torch.isfinite(stats["losses/qf_loss"])
                if global_step % args.policy_frequency == 0:  # TD3's delayed actor and target updates
                    actor_loss = agent.update_actor(data)
                    nonfinite |= ~torch.isfinite(actor_loss)
                    agent.update_targets()
                if global_step % LOG_EVERY == 0:
                    stop_if_diverged(nonfinite, global_step, run_dir)
                    for name, value in stats.items():
                        writer.add_scalar(name, value.item(), global_step)
                    writer.add_scalar("aeq/max_count", rb.max_count.item(), global_step)
                    log_familiarity_distribution(writer, data.familiarity, global_step)
                    if actor_loss is not None:
                        writer.add_scalar("losses/actor_loss", actor_loss.item(), global_step)
                    sps = int(global_step / (time.time() - start_time))
                    writer.add_scalar("charts/SPS", sps, global_step)

            if (global_step + 1) % args.eval_frequency == 0:
                stop_if_diverged(nonfinite, global_step, run_dir)  # never evaluate (and record) a diverged actor
                returns, lengths = evaluate(agent.actor, eval_env, args.eval_episodes, device)
                eval_rows.append([global_step + 1, float(returns.mean()), float(returns.std()), float(lengths.mean())])
                eval_csv.writerow(eval_rows[-1])
                eval_file.flush()
                writer.add_scalar("eval/return_mean", returns.mean(), global_step + 1)
            if bias_meter is not None and (global_step + 1) % args.bias_eval_frequency == 0:
                stop_if_diverged(nonfinite, global_step, run_dir)  # a NaN actor would drive the simulators
                bias_meter.record(global_step + 1, agent, rb, writer)
            if tracker is not None and (global_step + 1) % args.track_frequency == 0:
                tracker.record(global_step + 1, rb)

            stopping = Sigterm.received  # read once: a SIGTERM landing after this is handled after the next step
            if checkpoint_due(global_step + 1, args, stopping):
                writer.flush()  # the logs up to the checkpoint are on disk before it is
                loop = {"obs": torch.as_tensor(obs), "evaluations": eval_rows, "nonfinite": nonfinite,
                        "actor_loss": actor_loss, "wall_time_s": time.time() - start_time}
                save_checkpoint(f"{run_dir}/{CHECKPOINT}", training_state(global_step + 1, args, components, loop))
            if stopping:
                raise Preempted(global_step + 1, run_dir, checkpointed=args.checkpoint_frequency > 0)

        stop_if_diverged(nonfinite, args.total_timesteps, run_dir)
        # the paper's score: the mean of the last 10 evaluations
        final_score = float(np.mean([row[1] for row in eval_rows[-10:]]))
        writer.add_scalar("eval/final_score", final_score, args.total_timesteps)
        print(f"final score (mean of the last {min(10, len(eval_rows))} evaluations): {final_score:.2f}")
        if args.save_model:
            model_path = f"{run_dir}/{args.exp_name}.cleanrl_model"
            torch.save({"args": asdict(args), "actor": agent.actor.state_dict(), "qf": agent.qf.state_dict()},
                       model_path + ".tmp")
            os.replace(model_path + ".tmp", model_path)  # never leave a half-written checkpoint
            print(f"model saved to {model_path}")
        write_json(f"{run_dir}/{FINAL}", {"final_score": final_score, "global_step": args.total_timesteps,
                                          "wall_time_s": time.time() - start_time})  # last: it marks the run done
        return final_score
    finally:
        progress.close()
        eval_file.close()
        for instrument in (bias_meter, tracker):
            if instrument is not None:
                instrument.close()
        writer.close()
        env.close()
        eval_env.close()


def main():
    signal.signal(signal.SIGTERM, Sigterm.handle)
    args = tyro.cli(Args)
    try:
        if args.resume is not None:
            args = resume_args(args, sys.argv[1:])
        check_args(args)
        train(args)
    except (UsageError, TrainingDiverged) as e:
        sys.exit(f"error: {e}")
    except Preempted as e:
        print(e, file=sys.stderr)
        sys.exit(e.exit_code)
    except KeyboardInterrupt:
        sys.exit("interrupted: the logs and evaluations.csv written so far are kept")


if __name__ == "__main__":
    main()

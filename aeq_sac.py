# AEQ-SAC: REDQ's SAC with N critics and G critic updates per environment step, whose critic target is the
# ensemble mean penalised by the critics' standard deviation, scaled by how familiar the replayed transition is
# (Gong et al., IJCAI-23, Eq. 11 with SAC's entropy term). REDQ, SAC and SAC20 run from this file too.
# Top to bottom: Args, env, policy, critics, replay buffer (Eq. 10), target (Eq. 6-8, 11), updates (Eq. 14), loop;
# the machinery no equation touches (checkpoints, logs, the instruments) comes from aeq_utils/.
import math
import os
import random
import sys
from dataclasses import dataclass
from typing import Literal, NamedTuple

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from aeq_utils.bias import FreshEpisodeBiasMeter
from aeq_utils.checkpoint import EpisodeRecorder
from aeq_utils.checks import check_env, check_run_args
from aeq_utils.device import choose_device
from aeq_utils.endings import exit_codes
from aeq_utils.flags import parse_flags, resume_args
from aeq_utils.instruments import Instruments
from aeq_utils.kernels import ensemble_mlp, use_fused_where_it_matches
from aeq_utils.training_run import Run


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    run_name: str | None = None
    """the run's folder under runs/ (default: {env_id}__{exp_name}__{seed}__{unix time})"""
    seed: int = 1
    """seed of the experiment"""
    torch_deterministic: bool = True
    """deterministic CUDA kernels, so a same-seed GPU rerun repeats (`--no-torch-deterministic`: the fastest)"""
    cuda: bool = True
    """use CUDA when available (`--no-cuda`: the CPU)"""
    track: bool = False
    """track this experiment with Weights and Biases (`pip install wandb` first)"""
    wandb_project_name: str = "aeq"
    """the wandb's project name"""
    wandb_entity: str | None = None
    """the entity (team) of wandb's project"""
    capture_video: bool = False
    """whether to capture videos of the agent performances (into the run folder's `videos/`)"""
    save_model: bool = False
    """whether to save the actor, the critics and the args into `runs/{run_name}`"""

    # Algorithm specific arguments
    env_id: str = "HalfCheetah-v5"
    """the id of the environment (continuous actions)"""
    total_timesteps: int = 300_000
    """total timesteps of the experiment"""
    learning_rate: float = 3e-4
    """the learning rate of the critic, policy and alpha optimizers"""
    buffer_size: int = 1_000_000
    """the replay memory buffer size"""
    gamma: float = 0.99
    """the discount factor gamma"""
    tau: float = 0.005
    """target smoothing coefficient (REDQ's polyak = 1 - tau), applied after every critic update"""
    batch_size: int = 256
    """the batch size of samples from the replay memory"""
    learning_starts: int = 5_000
    """timestep to start learning (uniformly random actions before it)"""
    utd_ratio: int = 20
    """G, the number of critic updates per environment step (each on a fresh batch)"""
    policy_frequency: int = 20
    """update the policy and alpha after every this many critic updates, and always at the last of the G
    (REDQ's policy_update_delay)"""
    alpha: float = 0.2
    """the entropy coefficient when it is not tuned (--no-autotune)"""
    autotune: bool = True
    """automatic tuning of the entropy coefficient toward --target-entropy"""
    target_entropy: float | None = None
    """the entropy alpha is tuned toward, of the action as the env takes it (default: REDQ's per-task value, or
    -dim(A), shifted by the log of the action scale: see default_target_entropy)"""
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
    """measure the critics' estimation bias every this many steps into bias.csv (0: never)"""
    bias_eval_states: int = 1000
    """the number of states (the first 350 of each fresh episode) whose Monte-Carlo return the measurement takes"""
    bias_alpha: float | None = None
    """the alpha of the measured soft returns (default: the current alpha; REDQ's and the authors' code use 0.2,
    the initial value, also while alpha is tuned: --bias-alpha 0.2 draws Fig. 7 their way)"""
    track_indices: tuple[int, ...] = ()
    """replay-buffer slots whose count and familiarity go into familiarity.csv (Fig. 4: 0 100000 ... 400000)"""
    track_frequency: int = 1000
    """write the tracked slots' counts every this many steps"""
    # Long runs
    checkpoint_frequency: int = 0
    """write `runs/{run_name}/checkpoint.pt` every this many environment steps and at the end (0: never)"""
    resume: str | None = None
    """continue the run in this folder from its checkpoint (other flags must match its args.json, except
    --total-timesteps, which may grow, and --checkpoint-frequency, --save-model and --track/--wandb-*)"""


SCRIPT = "aeq_sac"
STD_TARGETS = ("aeq", "nf", "rf")  # targets that need the ensemble's standard deviation
# REDQ's (from MBPO) target entropies; any other task gets -dim(A)
TARGET_ENTROPY = {"Hopper": -1.0, "HalfCheetah": -3.0, "Walker2d": -3.0, "Ant": -4.0, "Humanoid": -2.0}
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # REDQ's clamp of the policy's log standard deviation


def check_args(args: Args) -> None:
    problems = check_run_args(
        args, positive=("total_timesteps", "buffer_size", "batch_size", "num_q", "num_min", "utd_ratio",
                        "policy_frequency", "eval_frequency", "eval_episodes", "learning_rate", "tau",
                        "bias_eval_states", "track_frequency"),
        non_negative=("alpha", "learning_starts", "bias_eval_frequency", "checkpoint_frequency"))
    if args.q_target in STD_TARGETS and args.num_q < 2:
        problems.append(f"--q-target {args.q_target} needs the critics' standard deviation: --num-q must be >= 2")
    if args.q_target == "redq" and args.num_min > args.num_q:
        problems.append(f"--num-min {args.num_min} is larger than the ensemble (--num-q {args.num_q})")
    if args.autotune and args.alpha != Args.alpha:
        problems.append(f"--alpha {args.alpha} is tuned away by autotuning: add --no-autotune to fix alpha")
    if not args.autotune and args.target_entropy is not None:
        problems.append("--target-entropy only matters with autotuning: drop --no-autotune or --target-entropy")
    if args.bias_alpha is not None and args.bias_alpha < 0:
        problems.append(f"--bias-alpha must not be negative, got {args.bias_alpha}")
    check_env(args, "AEQ-SAC", problems)  # raises every problem found, each on its own line


def make_env(env_id, seed, video_folder=None):
    def thunk():
        if video_folder is not None:
            os.environ.setdefault("MUJOCO_GL", "egl")  # MuJoCo renders offscreen on a headless machine
            env = gym.make(env_id, render_mode="rgb_array")
            env = gym.wrappers.RecordVideo(env, str(video_folder))
        else:
            env = gym.make(env_id)
        env = gym.wrappers.RecordEpisodeStatistics(env)
        env.action_space.seed(seed)
        return EpisodeRecorder(env)

    return thunk


class Actor(nn.Module):
    """The tanh-squashed Gaussian policy. forward(obs) is its deterministic action, tanh of the mean, scaled."""

    def __init__(self, obs_dim, act_dim, action_low, action_high, hidden_size=256):
        super().__init__()
        self.sizes = {"hidden_size": hidden_size}  # --save-model's file keeps them: the model rebuilds from it
        self.fc1 = nn.Linear(obs_dim, hidden_size)
        self.fc2 = nn.Linear(hidden_size, hidden_size)
        self.fc_mean = nn.Linear(hidden_size, act_dim)
        self.fc_logstd = nn.Linear(hidden_size, act_dim)
        low = torch.as_tensor(action_low, dtype=torch.float32)
        high = torch.as_tensor(action_high, dtype=torch.float32)
        self.register_buffer("action_scale", (high - low) / 2.0)
        self.register_buffer("action_bias", (high + low) / 2.0)

    def distribution(self, x):
        x = F.relu(self.fc1(x))
        x = F.relu(self.fc2(x))
        log_std = self.fc_logstd(x).clamp(LOG_STD_MIN, LOG_STD_MAX)
        return self.fc_mean(x), log_std

    def forward(self, x):
        mean, _ = self.distribution(x)
        return torch.tanh(mean) * self.action_scale + self.action_bias

    def get_action(self, x, noise=None):
        """A reparameterised sample a ~ pi(.|s), its log-probability [B], and the deterministic action.

        noise: the standard normal draws to use (default: fresh ones from torch's global generator)."""
        mean, log_std = self.distribution(x)
        std = log_std.exp()
        u = mean + std * (torch.randn_like(mean) if noise is None else noise)
        log_prob = tanh_gaussian_log_prob(u, mean, log_std, self.action_scale)
        action = torch.tanh(u) * self.action_scale + self.action_bias
        return action, log_prob, torch.tanh(mean) * self.action_scale + self.action_bias


def tanh_gaussian_log_prob(u, mean, log_std, action_scale):
    """log pi(a|s) of a = scale * tanh(u) + bias, u ~ N(mean, std^2), summed over action dimensions.

    The change of variables subtracts log(scale * (1 - tanh(u)^2)), written as 2 (log 2 - u - softplus(-2u)),
    which stays exact near the action bounds (REDQ and CleanRL add 1e-6 inside the log instead, which caps it)."""
    gaussian = -0.5 * ((u - mean) / log_std.exp()).pow(2) - log_std - 0.5 * math.log(2 * math.pi)
    log_det = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u)) + torch.log(action_scale)
    return (gaussian - log_det).sum(dim=-1)


def default_target_entropy(env_id, action_low, action_high):
    """REDQ's target entropy for the task (by name, any version), else -dim(A), in this script's action space.

    REDQ's targets are entropies of the action in [-1, 1], while log pi here is the density of the scaled action
    the env takes (tanh_gaussian_log_prob includes log scale), so the same target is REDQ's value plus
    sum(log scale): unchanged for actions in [-1, 1]; for Humanoid's [-0.4, 0.4]^17, -2 + 17 log 0.4 = -17.6.
    (REDQ's -2 unshifted lies above the largest entropy a policy can have there, 17 log 0.8 = -3.8, so alpha
    would grow for the whole run.)"""
    name = env_id.split(":")[-1].split("-")[0]
    scale = (np.asarray(action_high, dtype=np.float64) - np.asarray(action_low, dtype=np.float64)) / 2.0
    return TARGET_ENTROPY.get(name, -float(scale.size)) + float(np.log(scale).sum())


# The stock critics' forward and backward, written out by hand in aeq_utils/kernels.py with fewer passes over the
# activations (about 1.2x the critics' update on a CPU, docs/speed.md). It knows only the stock net: set this to
# False when you change `layers` (a LayerNorm, another activation) and autograd does the rest; a run that finds the
# two differ at its start trains `layers` as written, with a warning. Width and depth may change freely.
FUSED_CRITIC = True


class CriticEnsemble(nn.Module):
    """N independent Q-networks with stacked parameters, evaluated with batched matmuls.

    forward(obs, actions) returns [B, N]: column i is critic i's Q(s, a). Layer k of critic i is
    `weights[k][i]` ([in, out]) and `biases[k][i]` ([1, out]).
    """

    def __init__(self, num_q, obs_dim, act_dim, hidden_sizes=(256, 256)):
        super().__init__()
        self.sizes = {"num_q": num_q, "hidden_sizes": list(hidden_sizes)}  # kept with --save-model's file, as Actor's
        sizes = [obs_dim + act_dim, *hidden_sizes, 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            # nn.Linear's default init, U(-1/sqrt(fan_in), 1/sqrt(fan_in)), drawn separately per critic
            bound = 1.0 / math.sqrt(fan_in)
            self.weights.append(nn.Parameter(torch.empty(num_q, fan_in, fan_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(num_q, 1, fan_out).uniform_(-bound, bound)))
        self.fused = FUSED_CRITIC and len(hidden_sizes) == 2

    def layers(self, x):
        """x = [obs, actions], [B, in] -> [N, B, 1]."""
        h = x
        for k, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = torch.matmul(h, w) + b  # [N, B, out]: critic i computes h_i W_i + b_i (the first layer broadcasts x)
            if k < len(self.weights) - 1:
                h = F.relu(h)
        return h

    def forward(self, obs, actions):
        if self.fused:
            return ensemble_mlp(obs, actions, self.weights, self.biases)
        return self.layers(torch.cat([obs, actions], dim=-1)).squeeze(-1).T  # [N, B, 1] -> [B, N]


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
    `num_added` counts every add() (slot i holds add number i + k * capacity)."""

    def __init__(self, capacity, obs_dim, act_dim, device="cpu"):
        self.capacity, self.device = capacity, torch.device(device)
        # one row per transition, so sample() gathers a drawn transition in one contiguous read
        self.fields = [obs_dim, act_dim, 1, obs_dim, 1]
        self.storage = torch.zeros(capacity, sum(self.fields), device=self.device)
        self.obs, self.actions, self.rewards, self.next_obs, self.dones = self.storage.split(self.fields, dim=1)
        self.counts = torch.zeros(capacity, dtype=torch.int64, device=self.device)
        self.max_count = torch.zeros((), dtype=torch.int64, device=self.device)
        self.ptr, self.size, self.num_added = 0, 0, 0

    def __len__(self):
        return self.size

    def add(self, obs, action, reward, next_obs, terminated):
        i = self.ptr
        row = np.concatenate([np.ravel(obs), np.ravel(action), [reward], np.ravel(next_obs), [float(terminated)]])
        self.storage[i] = torch.as_tensor(row, dtype=torch.float32)  # one host-to-device copy
        self.counts[i] = 0  # a new transition has never been replayed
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
                "num_added": self.num_added}

    def load_state_dict(self, state):
        size = state["size"]
        if size > self.capacity or state["rows"].shape != (size, self.storage.shape[1]):
            raise ValueError(f"a buffer of {tuple(state['rows'].shape)} rows does not fit {tuple(self.storage.shape)}")
        self.storage[:size] = state["rows"]  # in place: obs, actions, ... are views of storage
        self.counts[:size] = state["counts"]
        self.max_count = state["max_count"].to(self.device)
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


class AEQSAC:
    """Policy, alpha, critic ensemble and its target, and their optimizers; each update is a function of a batch."""

    def __init__(self, args: Args, obs_dim, act_dim, action_low, action_high, device):
        self.args = args
        self.actor = Actor(obs_dim, act_dim, action_low, action_high).to(device)
        self.qf = CriticEnsemble(args.num_q, obs_dim, act_dim).to(device)
        self.qf_target = CriticEnsemble(args.num_q, obs_dim, act_dim).to(device)
        self.qf_target.load_state_dict(self.qf.state_dict())
        self.qf_target.requires_grad_(False)
        # Adam is elementwise, so one optimizer over the stacked parameters equals one Adam per critic
        self.q_optimizer = torch.optim.Adam(self.qf.parameters(), lr=args.learning_rate, fused=True)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=args.learning_rate, fused=True)
        # alpha lives on the device, so no update needs a host sync; log alpha starts at 0 (alpha 1) as in REDQ
        self.log_alpha = torch.tensor(0.0 if args.autotune else math.log(args.alpha) if args.alpha > 0 else -math.inf,
                                      device=device, requires_grad=args.autotune)
        # fused like the others: the unfused Adam reads its step count back with .item() at every step
        self.alpha_optimizer = (torch.optim.Adam([self.log_alpha], lr=args.learning_rate, fused=True)
                                if args.autotune else None)
        self.target_entropy = (args.target_entropy if args.target_entropy is not None
                               else default_target_entropy(args.env_id, action_low, action_high))

    @property
    def alpha(self):
        return self.log_alpha.detach().exp()

    STATE = ("actor", "qf", "qf_target", "q_optimizer", "actor_optimizer")

    def state_dict(self):
        state = {name: getattr(self, name).state_dict() for name in self.STATE}
        state["log_alpha"] = self.log_alpha.detach().clone()
        if self.alpha_optimizer is not None:
            state["alpha_optimizer"] = self.alpha_optimizer.state_dict()
        return state

    def load_state_dict(self, state):
        for name in self.STATE:
            getattr(self, name).load_state_dict(state[name])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])  # in place: alpha_optimizer holds this tensor
        if self.alpha_optimizer is not None:
            self.alpha_optimizer.load_state_dict(state["alpha_optimizer"])

    def update_critics(self, data: Batch):
        args = self.args
        with torch.no_grad():
            next_actions, next_log_prob, _ = self.actor.get_action(data.next_obs)  # a fresh a' ~ pi(.|s'), as REDQ
            next_q = self.qf_target(data.next_obs, next_actions)  # [B, N]
            target_value = ensemble_target(next_q, data.familiarity, args.q_target, args.beta_b, args.beta_s,
                                           args.num_min)
            # Eq. 11 with SAC's entropy term; dones are terminations only, so truncated episodes bootstrap
            next_q_value = data.rewards + args.gamma * (1.0 - data.dones) * (target_value - self.alpha * next_log_prob)
        q_values = self.qf(data.obs, data.actions)  # [B, N]
        # each critic's own MSE, summed: critic i's gradient is what it would get alone (REDQ sums N MSEs too)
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
            # Qbar minus the ensemble part of the target: (beta_b + beta_s F) sigma for aeq (Fig. 5)
            "aeq/penalty": (ensemble_mean - target_value).mean(),
        }

    def update_actor_and_alpha(self, data: Batch):
        # After this step's critic update (CleanRL's order; REDQ computes the policy loss before stepping the
        # critics, a difference of one step's change to the critics)
        actions, log_prob, _ = self.actor.get_action(data.obs)
        self.qf.requires_grad_(False)  # the policy's backward pass needs no critic weight gradients
        q_mean = self.qf(data.obs, actions).mean(dim=1)  # Eq. 14's SAC form: the mean of all N critics
        self.qf.requires_grad_(True)
        actor_loss = (self.alpha * log_prob - q_mean).mean()
        self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_optimizer.step()
        stats = {"losses/actor_loss": actor_loss.detach(), "charts/policy_entropy": -log_prob.detach().mean()}
        if self.alpha_optimizer is not None:
            # REDQ's alpha loss: log alpha rises while the entropy -log pi is below the target, falls above it
            alpha_loss = -(self.log_alpha * (log_prob.detach() + self.target_entropy)).mean()
            self.alpha_optimizer.zero_grad(set_to_none=True)
            alpha_loss.backward()
            self.alpha_optimizer.step()
            stats["losses/alpha_loss"] = alpha_loss.detach()
        stats["losses/alpha"] = self.alpha
        return stats

    @torch.no_grad()
    def update_targets(self):
        # one fused lerp over all critic tensors: target <- tau * online + (1 - tau) * target
        torch._foreach_lerp_(list(self.qf_target.parameters()), list(self.qf.parameters()), self.args.tau)


def step_env(env, obs, action, rb):
    """Steps `env`, stores the transition, and resets at an episode's end.

    Returns the observation to act on next and RecordEpisodeStatistics' info of a finished episode (or None).
    """
    next_obs, reward, terminated, truncated, info = env.step(action)
    # Gymnasium 1.x: bootstrap through truncation (done = terminated), and next_obs is always this episode's
    # own last observation, so no stored transition crosses an episode boundary
    rb.add(obs, action, reward, next_obs, terminated)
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


def train(args: Args):
    device = choose_device(args.cuda, args.torch_deterministic)
    run = Run(args, SCRIPT, device, CriticEnsemble, ReplayBuffer)  # runs/{run_name} or the --resume folder
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    env = make_env(args.env_id, args.seed, run.video_folder if args.capture_video else None)()
    eval_env = make_env(args.env_id, args.seed + 100)()
    obs_dim = int(np.prod(env.observation_space.shape))
    act_dim = int(np.prod(env.action_space.shape))
    agent = AEQSAC(args, obs_dim, act_dim, env.action_space.low, env.action_space.high, device)
    use_fused_where_it_matches(SCRIPT, agent.qf, agent.qf_target)  # else an edited `layers` would be ignored
    rb = ReplayBuffer(args.buffer_size, obs_dim, act_dim, device)
    instruments = Instruments(args, run.dir, FreshEpisodeBiasMeter, alpha=args.bias_alpha)  # bias.csv, familiarity.csv
    obs, _ = env.reset(seed=args.seed)
    eval_env.reset(seed=args.seed + 100)

    with run:  # closes the logs, the instruments, the envs and the folder's lock however the run ends
        # what a checkpoint saves; resuming restores them and returns the observation the run stopped at
        obs = run.start({"agent": agent, "rb": rb, "env": env, "eval_env": eval_env}, obs, instruments)
        for global_step in run.steps():
            if global_step < args.learning_starts:
                action = env.action_space.sample()
            else:
                with torch.no_grad():
                    action = agent.actor.get_action(torch.as_tensor(obs, dtype=torch.float32, device=device)[None])[0]
                    action = action[0].cpu().numpy()
            obs, episode = step_env(env, obs, action, rb)
            run.log_episode(global_step, episode)

            if global_step >= args.learning_starts:
                # G critic updates per environment step (UTD), each on a fresh batch that counts toward familiarity;
                # the policy and alpha every policy_frequency-th and at the last one (REDQ's policy_update_delay)
                for update in range(args.utd_ratio):
                    data = rb.sample(args.batch_size)
                    stats = agent.update_critics(data)
                    if (update + 1) % args.policy_frequency == 0 or update == args.utd_ratio - 1:
                        stats.update(agent.update_actor_and_alpha(data))
                    agent.update_targets()
                    run.record(stats)
                run.log_training(global_step, rb, data)

            if run.evaluation_due(global_step + 1):
                run.log_evaluation(global_step + 1, *evaluate(agent.actor, eval_env, args.eval_episodes, device))
            instruments.maybe_record(global_step + 1, agent, rb, run)
            run.maybe_checkpoint(global_step + 1, obs)  # and stops the run after a SIGTERM
        return run.finish({"actor": agent.actor, "qf": agent.qf, "log_alpha": agent.log_alpha})


def main():
    with exit_codes():  # one line and an exit code for each way a run ends early (aeq_utils/errors.py)
        args = parse_flags(Args)  # tyro.cli(Args), its errors in one line
        if args.resume is not None:
            args = resume_args(args, sys.argv[1:], SCRIPT)  # the run's own flags, from its args.json
        check_args(args)
        train(args)


if __name__ == "__main__":
    main()

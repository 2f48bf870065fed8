# AEQ-TD3: TD3 whose critic target is the ensemble mean penalised by the critics' standard
# deviation, scaled by how familiar the replayed transition is (Gong et al., IJCAI-23, Algorithm 1).
# Top to bottom: Args, env, actor, critics, replay buffer (Eq. 10), target (Eq. 6-8, 11), updates (Eq. 14), loop;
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

from aeq_utils.bias import RestoredStateBiasMeter
from aeq_utils.checkpoint import EpisodeRecorder
from aeq_utils.checks import check_env, check_run_args
from aeq_utils.device import choose_device
from aeq_utils.endings import exit_codes
from aeq_utils.flags import parse_flags, resume_args
from aeq_utils.instruments import Instruments
from aeq_utils.kernels import ensemble_mlp, use_fused_where_it_matches
from aeq_utils.training_run import Run
from aeq_utils.sim_state import get_sim_state, sim_state_size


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
    --total-timesteps, which may grow, and --checkpoint-frequency, --save-model and --track/--wandb-*)"""


SCRIPT = "aeq_td3"
STD_TARGETS = ("aeq", "nf", "rf")  # targets that need the ensemble's standard deviation


def check_args(args: Args) -> None:
    problems = check_run_args(
        args, positive=("total_timesteps", "buffer_size", "batch_size", "num_q", "num_min", "policy_frequency",
                        "eval_frequency", "eval_episodes", "learning_rate", "tau", "bias_eval_states",
                        "track_frequency"),
        non_negative=("policy_noise", "exploration_noise", "noise_clip", "learning_starts", "bias_eval_frequency",
                      "checkpoint_frequency"))
    if args.q_target in STD_TARGETS and args.num_q < 2:
        problems.append(f"--q-target {args.q_target} needs the critics' standard deviation: --num-q must be >= 2")
    if args.q_target == "redq" and args.num_min > args.num_q:
        problems.append(f"--num-min {args.num_min} is larger than the ensemble (--num-q {args.num_q})")
    check_env(args, "AEQ-TD3", problems)  # raises every problem found, each on its own line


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
    def __init__(self, obs_dim, act_dim, action_low, action_high, hidden_size=256):
        super().__init__()
        self.sizes = {"hidden_size": hidden_size}  # --save-model's file keeps them: the model rebuilds from it
        self.fc1 = nn.Linear(obs_dim, hidden_size)
        self.fc2 = nn.Linear(hidden_size, hidden_size)
        self.fc_mu = nn.Linear(hidden_size, act_dim)
        low = torch.as_tensor(action_low, dtype=torch.float32)
        high = torch.as_tensor(action_high, dtype=torch.float32)
        self.register_buffer("action_scale", (high - low) / 2.0)
        self.register_buffer("action_bias", (high + low) / 2.0)

    def forward(self, x):
        x = F.relu(self.fc1(x))
        x = F.relu(self.fc2(x))
        return torch.tanh(self.fc_mu(x)) * self.action_scale + self.action_bias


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
                "num_added": self.num_added, "sim_states": None if self.sim_states is None
                else torch.from_numpy(self.sim_states[: self.size].copy())}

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
    agent = AEQTD3(args, obs_dim, act_dim, env.action_space.low, env.action_space.high, device)
    use_fused_where_it_matches(SCRIPT, agent.qf, agent.qf_target)  # else an edited `layers` would be ignored
    rb = ReplayBuffer(args.buffer_size, obs_dim, act_dim, device,
                      sim_state_dim=sim_state_size(env) if args.bias_eval_frequency else 0)
    instruments = Instruments(args, run.dir, RestoredStateBiasMeter)  # bias.csv and familiarity.csv, if asked for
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
                    action = agent.actor(torch.as_tensor(obs, dtype=torch.float32, device=device)[None])[0]
                    action += torch.randn_like(action) * agent.actor.action_scale * args.exploration_noise
                    action = action.clamp(agent.action_low, agent.action_high).cpu().numpy()
            obs, episode = step_env(env, obs, action, rb)
            run.log_episode(global_step, episode)

            if global_step >= args.learning_starts:
                data = rb.sample(args.batch_size)
                stats = agent.update_critics(data)
                if global_step % args.policy_frequency == 0:  # TD3's delayed actor and target updates
                    stats["losses/actor_loss"] = agent.update_actor(data)
                    agent.update_targets()
                run.record(stats)
                run.log_training(global_step, rb, data)

            if run.evaluation_due(global_step + 1):
                run.log_evaluation(global_step + 1, *evaluate(agent.actor, eval_env, args.eval_episodes, device))
            instruments.maybe_record(global_step + 1, agent, rb, run)
            run.maybe_checkpoint(global_step + 1, obs)  # and stops the run after a SIGTERM
        return run.finish({"actor": agent.actor, "qf": agent.qf})


def main():
    with exit_codes():  # one line and an exit code for each way a run ends early (aeq_utils/errors.py)
        args = parse_flags(Args)  # tyro.cli(Args), its errors in one line
        if args.resume is not None:
            args = resume_args(args, sys.argv[1:], SCRIPT)  # the run's own flags, from its args.json
        check_args(args)
        train(args)


if __name__ == "__main__":
    main()

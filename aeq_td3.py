# AEQ-TD3: TD3 whose critic target is the ensemble mean penalised by the critics' standard
# deviation, scaled by how familiar the replayed transition is (Gong et al., IJCAI-23, Algorithm 1).
import csv
import json
import math
import os
import random
import sys
import time
from dataclasses import asdict, dataclass, fields
from typing import Literal, NamedTuple

import gymnasium as gym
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


SCRIPT = "aeq_td3"
STD_TARGETS = ("aeq", "nf", "rf")  # targets that need the ensemble's standard deviation
LOG_EVERY = 100  # steps between TensorBoard writes (each one synchronises with the device)
MAX_SEED = 2**32 - 1 - 100


class UsageError(Exception):
    """Bad input, reported as one line before training starts."""


def check_args(args: Args) -> None:
    for f in fields(args):
        value = getattr(args, f.name)
        if isinstance(value, float) and not math.isfinite(value):
            raise UsageError(f"--{f.name.replace('_', '-')} must be finite, got {value}")
    positive = ("total_timesteps", "buffer_size", "batch_size", "num_q", "num_min",
                "policy_frequency", "eval_frequency", "eval_episodes", "learning_rate", "tau")
    for name in positive:
        if getattr(args, name) <= 0:
            raise UsageError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    for name in ("policy_noise", "exploration_noise", "noise_clip", "learning_starts"):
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
    if args.q_target in STD_TARGETS and args.num_q < 2:
        raise UsageError(f"--q-target {args.q_target} needs the critics' standard deviation: --num-q must be >= 2")
    if args.q_target == "redq" and args.num_min > args.num_q:
        raise UsageError(f"--num-min {args.num_min} is larger than the ensemble (--num-q {args.num_q})")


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
        return env

    return thunk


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
    """

    def __init__(self, capacity, obs_dim, act_dim, device="cpu"):
        self.capacity, self.device = capacity, torch.device(device)
        # one row per transition, so sample() gathers a drawn transition in one contiguous read
        self.fields = [obs_dim, act_dim, 1, obs_dim, 1]
        self.storage = torch.zeros(capacity, sum(self.fields), device=self.device)
        self.obs, self.actions, self.rewards, self.next_obs, self.dones = self.storage.split(self.fields, dim=1)
        self.counts = torch.zeros(capacity, dtype=torch.int64, device=self.device)
        self.max_count = torch.zeros((), dtype=torch.int64, device=self.device)
        self.ptr, self.size = 0, 0

    def __len__(self):
        return self.size

    def add(self, obs, action, reward, next_obs, terminated):
        i = self.ptr
        row = np.concatenate([np.ravel(obs), np.ravel(action), [reward], np.ravel(next_obs), [float(terminated)]])
        self.storage[i] = torch.as_tensor(row, dtype=torch.float32)  # one host-to-device copy
        self.counts[i] = 0  # a new transition has never been replayed
        self.ptr = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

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


class TrainingDiverged(Exception):
    pass


def stop_if_diverged(nonfinite, global_step, run_dir):
    """Reads the device-side flag set by any NaN or inf loss (one host sync)."""
    if nonfinite.item():
        raise TrainingDiverged(f"training diverged by step {global_step}: a critic or actor loss is NaN or inf "
                               f"(the logs so far are in {run_dir})")


def train(args: Args):
    run_name = args.run_name or f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir = f"runs/{run_name}"
    if os.path.exists(run_dir):  # never write into another run's logs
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
    rb = ReplayBuffer(args.buffer_size, obs_dim, act_dim, device)

    writer = SummaryWriter(run_dir)
    with open(f"{run_dir}/args.json", "w") as f:  # what scripts/report.py (and a resume) read back
        json.dump({"script": SCRIPT, "args": asdict(args)}, f, indent=1)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()))
    eval_file = open(f"{run_dir}/evaluations.csv", "w", newline="")
    eval_csv = csv.writer(eval_file)
    eval_csv.writerow(["global_step", "return_mean", "return_std", "length_mean"])
    eval_file.flush()
    eval_means = []

    obs, _ = env.reset(seed=args.seed)
    eval_env.reset(seed=args.seed + 100)
    nonfinite = torch.zeros((), dtype=torch.bool, device=device)  # set on device, read only when logging or evaluating
    stats, actor_loss = {}, None
    start_time = time.time()
    progress = tqdm(range(args.total_timesteps), disable=not sys.stdout.isatty(), mininterval=1.0)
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
                    if actor_loss is not None:
                        writer.add_scalar("losses/actor_loss", actor_loss.item(), global_step)
                    sps = int(global_step / (time.time() - start_time))
                    writer.add_scalar("charts/SPS", sps, global_step)

            if (global_step + 1) % args.eval_frequency == 0:
                stop_if_diverged(nonfinite, global_step, run_dir)  # never evaluate (and record) a diverged actor
                returns, lengths = evaluate(agent.actor, eval_env, args.eval_episodes, device)
                eval_csv.writerow([global_step + 1, returns.mean(), returns.std(), lengths.mean()])
                eval_file.flush()
                eval_means.append(returns.mean())
                writer.add_scalar("eval/return_mean", returns.mean(), global_step + 1)

        stop_if_diverged(nonfinite, args.total_timesteps, run_dir)
        # the paper's score: the mean of the last 10 evaluations
        final_score = float(np.mean(eval_means[-10:]))
        writer.add_scalar("eval/final_score", final_score, args.total_timesteps)
        print(f"final score (mean of the last {min(10, len(eval_means))} evaluations): {final_score:.2f}")
        if args.save_model:
            model_path = f"{run_dir}/{args.exp_name}.cleanrl_model"
            torch.save({"args": asdict(args), "actor": agent.actor.state_dict(), "qf": agent.qf.state_dict()},
                       model_path + ".tmp")
            os.replace(model_path + ".tmp", model_path)  # never leave a half-written checkpoint
            print(f"model saved to {model_path}")
        return final_score
    finally:
        progress.close()
        eval_file.close()
        writer.close()
        env.close()
        eval_env.close()


def main():
    args = tyro.cli(Args)
    try:
        check_args(args)
        train(args)
    except (UsageError, TrainingDiverged) as e:
        sys.exit(f"error: {e}")
    except KeyboardInterrupt:
        sys.exit("interrupted: the logs and evaluations.csv written so far are kept")


if __name__ == "__main__":
    main()

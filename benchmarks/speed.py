"""Learning-phase speed of aeq_td3.AEQTD3 and aeq_sac.AEQSAC (stacked critic ensembles) against per-critic loop
baselines with the authors' structure, and each step against its fp32 matmul roofline.

    python benchmarks/speed.py --threads 1          # a few minutes on 2 CPU cores
    python benchmarks/speed.py --steps 5 --rounds 1 --sac-steps 1 --sac-utd 2  # smoke run
    python benchmarks/speed.py --threads 1 --against 38c59f2  # also the scripts of that commit, in the same rounds

Timings on a shared machine are noisy, so the variants run in interleaved rounds (A B C D, D C B A, ...)
and the table reports each variant's median and the ratio of medians, which is what should be compared.
"""
import argparse
import copy
import functools
import importlib.util
import json
import os
import platform
import re
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # run as a script too
import aeq_sac  # noqa: E402
import aeq_td3  # noqa: E402
from aeq_td3 import Actor, Args, Batch, ReplayBuffer  # noqa: E402

ENV_ID = "HalfCheetah-v5"
# what the timed runs read: the wall clock, or with --clock cpu this process's CPU time, which on a machine shared
# with other jobs counts only this process's work (with --threads 1, one core's)
CLOCK = {"wall": time.perf_counter, "cpu": time.process_time}
clock = CLOCK["wall"]
SAMPLE_CAPACITY, SAMPLE_SIZES = 1_000_000, (1_000_000, 100_000, 10_000)
STAT_KEYS = ("losses/qf_loss", "losses/qf_values", "aeq/ensemble_mean_q", "aeq/uncertainty",
             "aeq/familiarity", "aeq/penalty")


def sync(device):
    """Waits for the work queued on a GPU, so that a clock read after it counts that work."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class LoopCritic(nn.Module):
    """One 256-256 Q-network, Q(s, a) -> [B]."""

    def __init__(self, obs_dim, act_dim, hidden=256):
        super().__init__()
        self.l1 = nn.Linear(obs_dim + act_dim, hidden)
        self.l2 = nn.Linear(hidden, hidden)
        self.l3 = nn.Linear(hidden, 1)

    def forward(self, obs, actions):
        x = F.relu(self.l1(torch.cat([obs, actions], dim=-1)))
        return self.l3(F.relu(self.l2(x))).squeeze(-1)


def loop_target(q_list, familiarity, mode, beta_b, beta_s, num_min=2):
    """The baseline's own target from a Python list of the N target critics' outputs ([B] each), written out
    as per-critic code computes it rather than with the scripts' ensemble_target, so that agreement of the two
    is evidence about the target: the mean as a sum over the list / N, the N - 1 sample std from the squared
    deviations, the min as a running elementwise minimum, REDQ's min over a random subset of num_min critics.
    The random draws are those of ensemble_target, in the same order: one randperm(N) per call for REDQ, one
    uniform per row for RF's F = 1 - U, so that both see the same numbers."""
    n = len(q_list)
    if mode in ("min", "redq"):
        if mode == "redq":
            subset = torch.randperm(n, device=q_list[0].device)[:num_min].tolist()
            q_list = [q_list[i] for i in subset]
        smallest = q_list[0]
        for q in q_list[1:]:
            smallest = torch.minimum(smallest, q)
        return smallest
    mean = sum(q_list) / n
    if mode == "mean":
        return mean
    sigma = torch.sqrt(sum((q - mean) ** 2 for q in q_list) / (n - 1))
    if mode == "nf":
        return mean - beta_b * sigma
    if mode == "aeq":
        f = familiarity.reshape(-1)
    elif mode == "rf":
        f = 1.0 - torch.rand(mean.shape, dtype=mean.dtype, device=mean.device)
    else:
        raise ValueError(f"unknown target mode {mode!r}")
    return mean - (beta_b + beta_s * f) * sigma


def loop_critic_step(critics, optimizers, data, next_q, target_value, next_q_value):
    """The authors' critic regression: each of the N modules' own MSE to the same y, summed, N optimizer steps;
    returns the same statistics as the scripts' update_critics."""
    q_list = [c(data.obs, data.actions) for c in critics]
    qf_loss = sum(F.mse_loss(q, next_q_value) for q in q_list)
    for opt in optimizers:
        opt.zero_grad(set_to_none=True)
    qf_loss.backward()
    for opt in optimizers:
        opt.step()
    ensemble_mean = next_q.mean(dim=1)
    return {
        "losses/qf_loss": qf_loss.detach(),
        "losses/qf_values": torch.stack(q_list, dim=1).detach().mean(),
        "aeq/ensemble_mean_q": ensemble_mean.mean(),
        "aeq/uncertainty": next_q.std(dim=1).mean() if next_q.shape[1] > 1 else next_q.new_zeros(()),
        "aeq/familiarity": data.familiarity.mean(),
        "aeq/penalty": (ensemble_mean - target_value).mean(),
    }


class LoopAEQTD3:
    """The baseline: AEQTD3's update with the structure of the authors' code (gxywy/AEQ, AEQ-TD3/TD3.py).

    A list of N separate critic modules, N target copies and N Adam optimizers; Python loops over the
    critics for the target, the Q predictions and the actor's mean-of-N loss, and a per-parameter loop for
    the soft target update. The mathematics (and the order of random draws) is that of aeq_td3.AEQTD3, so
    both do the same work and a timing ratio compares only the critic structure.
    """

    def __init__(self, args: Args, obs_dim, act_dim, action_low, action_high, device):
        self.args = args
        self.actor = Actor(obs_dim, act_dim, action_low, action_high).to(device)
        self.actor_target = copy.deepcopy(self.actor)
        self.critics = [LoopCritic(obs_dim, act_dim).to(device) for _ in range(args.num_q)]
        self.critic_targets = [copy.deepcopy(c) for c in self.critics]
        self.critic_optimizers = [torch.optim.Adam(c.parameters(), lr=args.learning_rate) for c in self.critics]
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=args.learning_rate)
        self.action_low = torch.as_tensor(action_low, dtype=torch.float32, device=device)
        self.action_high = torch.as_tensor(action_high, dtype=torch.float32, device=device)

    def update_critics(self, data: Batch):
        args = self.args
        with torch.no_grad():
            noise = (torch.randn_like(data.actions) * args.policy_noise).clamp(-args.noise_clip, args.noise_clip)
            next_actions = self.actor_target(data.next_obs) + noise * self.actor_target.action_scale
            next_actions = next_actions.clamp(self.action_low, self.action_high)
            next_q_list = [t(data.next_obs, next_actions) for t in self.critic_targets]
            target_value = loop_target(next_q_list, data.familiarity, args.q_target, args.beta_b, args.beta_s,
                                       args.num_min)
            next_q = torch.stack(next_q_list, dim=1)  # [B, N], for the statistics
            next_q_value = data.rewards + args.gamma * (1.0 - data.dones) * target_value
        return loop_critic_step(self.critics, self.critic_optimizers, data, next_q, target_value, next_q_value)

    def update_actor(self, data: Batch):
        # frozen like AEQTD3's critics, so both skip the critic weight gradients and do equal work
        for c in self.critics:
            c.requires_grad_(False)
        actions = self.actor(data.obs)
        actor_loss = -sum(c(data.obs, actions).mean() for c in self.critics) / len(self.critics)
        for c in self.critics:
            c.requires_grad_(True)
        self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_optimizer.step()
        return actor_loss.detach()

    @torch.no_grad()
    def update_targets(self):
        tau = self.args.tau
        for net, target in [*zip(self.critics, self.critic_targets), (self.actor, self.actor_target)]:
            for p, tp in zip(net.parameters(), target.parameters()):
                tp.data.copy_(tau * p.data + (1 - tau) * tp.data)


class LoopAEQSAC:
    """The AEQ-SAC baseline: aeq_sac.AEQSAC's updates with the structure of the authors' AEQ-SAC (REDQ's code,
    gxywy/AEQ): N critic modules, N target copies and N Adam optimizers, Python loops over the critics for the
    target, the Q predictions and the policy's mean-of-N loss, a per-parameter loop for the soft update. The
    mathematics and the order of random draws are AEQSAC's, and alpha stays a device tensor in both (REDQ reads it
    back with .item() at every update, which costs nothing on a CPU), so a ratio compares the critic structure."""

    def __init__(self, args: aeq_sac.Args, obs_dim, act_dim, action_low, action_high, device):
        self.args = args
        self.actor = aeq_sac.Actor(obs_dim, act_dim, action_low, action_high).to(device)
        self.critics = [LoopCritic(obs_dim, act_dim).to(device) for _ in range(args.num_q)]
        self.critic_targets = [copy.deepcopy(c).requires_grad_(False) for c in self.critics]
        self.critic_optimizers = [torch.optim.Adam(c.parameters(), lr=args.learning_rate) for c in self.critics]
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=args.learning_rate)
        self.log_alpha = torch.zeros((), device=device, requires_grad=True)  # autotuned, from alpha = 1 as AEQSAC
        self.alpha_optimizer = torch.optim.Adam([self.log_alpha], lr=args.learning_rate)
        self.target_entropy = aeq_sac.default_target_entropy(args.env_id, action_low, action_high)

    def update_critics(self, data: Batch):
        args = self.args
        alpha = self.log_alpha.detach().exp()
        with torch.no_grad():
            next_actions, next_log_prob, _ = self.actor.get_action(data.next_obs)
            next_q_list = [t(data.next_obs, next_actions) for t in self.critic_targets]
            target_value = loop_target(next_q_list, data.familiarity, args.q_target, args.beta_b, args.beta_s,
                                       args.num_min)
            next_q = torch.stack(next_q_list, dim=1)  # [B, N], for the statistics
            next_q_value = data.rewards + args.gamma * (1.0 - data.dones) * (target_value - alpha * next_log_prob)
        return loop_critic_step(self.critics, self.critic_optimizers, data, next_q, target_value, next_q_value)

    def update_actor_and_alpha(self, data: Batch):
        actions, log_prob, _ = self.actor.get_action(data.obs)
        for c in self.critics:
            c.requires_grad_(False)
        q_mean = torch.stack([c(data.obs, actions) for c in self.critics], dim=1).mean(dim=1)
        for c in self.critics:
            c.requires_grad_(True)
        actor_loss = (self.log_alpha.detach().exp() * log_prob - q_mean).mean()
        self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_optimizer.step()
        alpha_loss = -(self.log_alpha * (log_prob.detach() + self.target_entropy)).mean()
        self.alpha_optimizer.zero_grad(set_to_none=True)
        alpha_loss.backward()
        self.alpha_optimizer.step()
        return {"losses/actor_loss": actor_loss.detach(), "charts/policy_entropy": -log_prob.detach().mean(),
                "losses/alpha_loss": alpha_loss.detach(), "losses/alpha": self.log_alpha.detach().exp()}

    @torch.no_grad()
    def update_targets(self):
        tau = self.args.tau
        for net, target in zip(self.critics, self.critic_targets):
            for p, tp in zip(net.parameters(), target.parameters()):
                tp.data.copy_(tau * p.data + (1 - tau) * tp.data)


def sac_learning_step(agent, rb, batch_size, utd_ratio, policy_frequency):
    """aeq_sac.train's updates after one environment step: G critic updates on fresh batches, the policy and
    alpha at every policy_frequency-th and at the last, the targets after each."""
    for update in range(utd_ratio):
        data = rb.sample(batch_size)
        agent.update_critics(data)
        if (update + 1) % policy_frequency == 0 or update == utd_ratio - 1:
            agent.update_actor_and_alpha(data)
        agent.update_targets()


def compare_sac_updates(obs_dim=17, act_dim=6, num_q=5, q_target="aeq", seed=0, device="cpu", batch_size=256,
                        utd_ratio=3, dtype=torch.float64):
    """`utd_ratio` SAC updates (critics, policy and alpha at the last, targets) on LoopAEQSAC and AEQSAC from
    the same weights, buffer and RNG state; the differences of the last update's statistics and of all weights.
    Both run in `dtype`: in float64 the two orders of summation agree to ~1e-14, so the check is tight on any
    CPU; in float32 its tolerance (see `tolerances`) is too loose to say much. Raises AssertionError beyond it."""
    args = aeq_sac.Args(num_q=num_q, q_target=q_target, utd_ratio=utd_ratio, policy_frequency=utd_ratio)
    loop, ens = same_weights(LoopAEQSAC, aeq_sac.AEQSAC, args, obs_dim, act_dim, seed, device, dtype)
    outs = {}
    for name, agent in (("loop", loop), ("ensemble", ens)):
        torch.manual_seed(seed + 1)  # same batches and policy samples
        rb = CastBuffer(filled_test_buffer(batch_size, obs_dim, act_dim, device, seed), dtype)
        sac_learning_step(agent, rb, batch_size, utd_ratio, utd_ratio)
        data = rb.sample(batch_size)
        torch.manual_seed(seed + 2)
        stats = {**agent.update_critics(data), **agent.update_actor_and_alpha(data)}
        outs[name] = {k: v.item() for k, v in stats.items()}
        outs[name]["log_alpha"] = agent.log_alpha.item()
    return checked_diffs(outs, loop, ens, ["actor", "qf", "qf_target"],
                         tolerances(dtype, args.learning_rate, utd_ratio + 1),
                         f"LoopAEQSAC and AEQSAC (N={num_q}, {q_target})")


@torch.no_grad()
def copy_loop_to_ensemble(loop, ens):
    """Gives `ens` (AEQTD3 or AEQSAC) the loop agent's actor(s), critics and critic targets, each list of N
    LoopCritics stacked into a CriticEnsemble (nn.Linear's [out, in] -> the ensemble's [in, out])."""
    ens.actor.load_state_dict(loop.actor.state_dict())
    if hasattr(ens, "actor_target"):
        ens.actor_target.load_state_dict(loop.actor_target.state_dict())
    for critics, ensemble in ((loop.critics, ens.qf), (loop.critic_targets, ens.qf_target)):
        for k, name in enumerate(("l1", "l2", "l3")):
            layers = [getattr(c, name) for c in critics]
            ensemble.weights[k].copy_(torch.stack([layer.weight.T for layer in layers]))
            ensemble.biases[k].copy_(torch.stack([layer.bias[None] for layer in layers]))


def filled_test_buffer(batch_size, obs_dim, act_dim, device, seed):
    """A small buffer of random transitions, sampled a few times so that the familiarity is not zero."""
    rb = ReplayBuffer(4 * batch_size, obs_dim, act_dim, device)
    g = torch.Generator().manual_seed(seed)
    for _ in range(rb.capacity):
        rb.add(torch.randn(obs_dim, generator=g), torch.rand(act_dim, generator=g) * 2 - 1,
               torch.randn((), generator=g), torch.randn(obs_dim, generator=g), bool(torch.rand((), generator=g) < 0.1))
    for _ in range(3):
        rb.sample(batch_size)
    return rb


def cast_agent(agent, dtype):
    """Casts an agent's networks, its float tensors (log alpha, action bounds) and its lists of networks to
    `dtype` in place: each Parameter keeps its identity, so the optimizers still hold them."""
    for value in vars(agent).values():
        for item in value if isinstance(value, list) else [value]:
            if isinstance(item, nn.Module):
                item.to(dtype)
            elif isinstance(item, torch.Tensor) and item.is_floating_point():
                item.data = item.data.to(dtype)
    return agent


class CastBuffer:
    """A ReplayBuffer whose batches come in `dtype` (the scripts' buffers store float32)."""

    def __init__(self, rb, dtype):
        self.rb, self.dtype = rb, dtype

    def sample(self, batch_size):
        batch = self.rb.sample(batch_size)
        return type(batch)(*(t.to(self.dtype) if t.is_floating_point() else t for t in batch))


def same_weights(loop_class, ensemble_class, args, obs_dim, act_dim, seed, device, dtype):
    """A loop baseline and an ensemble agent for `args`, made after torch.manual_seed(seed) and cast to `dtype`,
    the ensemble given the loop's weights."""
    low, high = -np.ones(act_dim, dtype=np.float32), np.ones(act_dim, dtype=np.float32)
    torch.manual_seed(seed)
    loop = cast_agent(loop_class(args, obs_dim, act_dim, low, high, device), dtype)
    ens = cast_agent(ensemble_class(args, obs_dim, act_dim, low, high, device), dtype)
    copy_loop_to_ensemble(loop, ens)
    return loop, ens


def parameter_diffs(ens, loop, names):
    """The largest difference per module between `ens`'s parameters and the loop agent's, stacked."""
    check = copy.deepcopy(ens)
    copy_loop_to_ensemble(loop, check)
    return {name: max((pa - pb).abs().max().item() for pa, pb in zip(getattr(ens, name).parameters(),
                                                                     getattr(check, name).parameters()))
            for name in names}


# At most this many roundings meet in one compared number: B * N = 640 loss terms at the tests' batch, 256-long dot
# products through 3 layers, and their backward
ROUNDINGS = 10_000
ADAM_EPS = 1e-8  # torch.optim.Adam's default, which both implementations use


def tolerances(dtype, learning_rate, updates):
    """How far two correct implementations that sum in different orders may differ, from the precision alone:
    a statistic by ROUNDINGS * eps of its size (each rounding is at most eps); a parameter by each Adam step's
    sensitivity to its gradient's rounding. Adam's step lr * g / (|g| + eps_adam) changes by at most
    lr / eps_adam per unit of g, so a gradient rounded by ROUNDINGS * eps (of a sum of O(1) terms) moves a
    parameter by up to updates * lr * ROUNDINGS * eps / eps_adam. A real difference moves a parameter by about a
    whole step, lr (Adam normalises the gradient), and a statistic by much more than its rounding."""
    eps = torch.finfo(dtype).eps
    return ROUNDINGS * eps, updates * learning_rate * ROUNDINGS * eps / ADAM_EPS


def checked_diffs(outs, loop, ens, modules, tols, what):
    """The differences of the two agents' statistics in `outs` ({"loop": ..., "ensemble": ...}) and of their
    `modules`' parameters. Raises AssertionError where one exceeds `tols` = (relative to a statistic's size,
    absolute for a parameter)."""
    diffs = {k: abs(outs["loop"][k] - outs["ensemble"][k]) for k in outs["loop"]}
    diffs.update(parameter_diffs(ens, loop, modules))
    relative, parameter = tols
    scale = {k: max(1.0, abs(outs["loop"][k])) for k in outs["loop"]}
    bad = {k: d for k, d in diffs.items() if d > (relative * scale[k] if k in scale else parameter)}
    if bad:
        raise AssertionError(f"{what} disagree: {bad}")
    return diffs


def compare_updates(obs_dim=17, act_dim=6, num_q=5, q_target="aeq", seed=0, device="cpu", batch_size=256,
                    dtype=torch.float64):
    """One update_critics, update_actor and update_targets on both implementations from the same weights,
    batch and RNG state, in `dtype`. Returns the largest absolute differences; raises AssertionError beyond
    `tolerances(dtype, ...)`."""
    args = Args(num_q=num_q, q_target=q_target)
    loop, ens = same_weights(LoopAEQTD3, aeq_td3.AEQTD3, args, obs_dim, act_dim, seed, device, dtype)
    data = CastBuffer(filled_test_buffer(batch_size, obs_dim, act_dim, device, seed), dtype).sample(batch_size)
    outs = {}
    for name, agent in (("loop", loop), ("ensemble", ens)):
        torch.manual_seed(seed + 1)  # same target-policy noise
        stats = agent.update_critics(data)
        actor_loss = agent.update_actor(data)
        agent.update_targets()
        outs[name] = {**{k: stats[k].item() for k in STAT_KEYS}, "actor_loss": actor_loss.item()}
    return checked_diffs(outs, loop, ens, ["actor", "actor_target", "qf", "qf_target"],
                         tolerances(dtype, args.learning_rate, 1), f"LoopAEQTD3 and AEQTD3 (N={num_q}, {q_target})")


def scripts_at(rev):
    """aeq_td3.py and aeq_sac.py as they were at git revision `rev`, imported as modules of their own, with the
    aeq_utils/ of that revision (its kernels are part of what is timed) as a package of its own."""
    root, folder, modules = os.path.dirname(os.path.dirname(os.path.abspath(__file__))), tempfile.mkdtemp(), {}
    package = f"aeq_utils_at_{rev}"

    def source(path):
        text = subprocess.run(["git", "show", f"{rev}:{path}"], cwd=root, capture_output=True, text=True,
                              check=True).stdout
        return re.sub(r"^(\s*)(from|import) aeq_utils\b", rf"\1\2 {package}", text, flags=re.MULTILINE)

    listed = subprocess.run(["git", "ls-tree", "--name-only", f"{rev}:aeq_utils"], cwd=root, capture_output=True,
                            text=True)
    if listed.returncode == 0:  # revisions before aeq_utils/ existed import nothing from it
        os.makedirs(os.path.join(folder, package))
        for name in listed.stdout.split():
            if name.endswith(".py"):
                with open(os.path.join(folder, package, name), "w") as f:
                    f.write(source(f"aeq_utils/{name}"))
        sys.path.insert(0, folder)
    for name in ("aeq_td3", "aeq_sac"):
        path = os.path.join(folder, f"{name}_at_{rev}.py")
        with open(path, "w") as f:
            f.write(source(f"{name}.py"))
        spec = importlib.util.spec_from_file_location(f"{name}_at_{rev}", path)
        modules[name] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(modules[name])
    return modules


class Runner:
    """One variant's env, replay buffer, agent and current observation, persisting across rounds: the setup and
    the loop both scripts share. TD3Runner and SACRunner say what differs: act(obs), the action for a [1, obs_dim]
    observation, and learn(), the updates after an environment step. `script` is the module whose Args, make_env,
    ReplayBuffer and step_env it runs (aeq_td3 or aeq_sac, or an older revision's); `agent_class` its ensemble
    agent or a loop baseline; `fields` the Args beside num_q, seed and buffer_size."""

    def __init__(self, script, agent_class, num_q, device, seed, prefill, buffer_size, env_id=ENV_ID, **fields):
        self.device = device
        self.args = script.Args(num_q=num_q, seed=seed, buffer_size=buffer_size, env_id=env_id, **fields)
        torch.manual_seed(seed)
        self.env = script.make_env(env_id, seed)()
        obs_dim = int(np.prod(self.env.observation_space.shape))
        act_dim = int(np.prod(self.env.action_space.shape))
        low, high = self.env.action_space.low, self.env.action_space.high
        self.agent = agent_class(self.args, obs_dim, act_dim, low, high, device)
        self.rb = script.ReplayBuffer(buffer_size, obs_dim, act_dim, device)
        self.step_env = script.step_env
        self.obs, _ = self.env.reset(seed=seed)
        start = clock()
        for _ in range(prefill):  # uniformly random actions, as before learning_starts
            self.obs, _ = self.step_env(self.env, self.obs, self.env.action_space.sample(), self.rb)
        self.random_step_s = (clock() - start) / max(prefill, 1)  # a step before learning starts

    def run(self, steps):
        """`steps` learning-phase environment steps of the script's train loop (act, env step, learn), minus
        logging. Returns environment steps per second."""
        start = clock()
        for _ in range(steps):
            with torch.no_grad():
                action = self.act(torch.as_tensor(self.obs, dtype=torch.float32, device=self.device)[None])
            self.obs, _ = self.step_env(self.env, self.obs, action, self.rb)
            self.learn()
        sync(self.device)
        return steps / (clock() - start)


class TD3Runner(Runner):
    """aeq_td3.train's learning phase: the actor's action plus exploration noise; after each environment step
    one sample(256) and update_critics, and every policy_frequency-th step update_actor and update_targets.
    `impl` "ensemble" runs the script's AEQTD3 (with compile_mode, its updates under torch.compile), "loop"
    LoopAEQTD3."""

    def __init__(self, impl, num_q, q_target, device, seed, prefill, buffer_size, compile_mode=None, script=aeq_td3,
                 **fields):
        super().__init__(script, script.AEQTD3 if impl == "ensemble" else LoopAEQTD3, num_q, device, seed, prefill,
                         buffer_size, q_target=q_target, **fields)
        if compile_mode:
            for update in ("update_critics", "update_actor", "update_targets"):
                setattr(self.agent, update, torch.compile(getattr(self.agent, update), mode=compile_mode))
        self.step = 0

    def act(self, obs):
        agent = self.agent
        action = agent.actor(obs)[0]
        action += torch.randn_like(action) * agent.actor.action_scale * self.args.exploration_noise
        return action.clamp(agent.action_low, agent.action_high).cpu().numpy()

    def learn(self):
        data = self.rb.sample(self.args.batch_size)
        self.agent.update_critics(data)
        if self.step % self.args.policy_frequency == 0:
            self.agent.update_actor(data)
            self.agent.update_targets()
        self.step += 1


class SACRunner(Runner):
    """aeq_sac.train's learning phase: an action sampled from the policy; after each environment step its G
    updates (sac_learning_step). `impl` "ensemble" runs the script's AEQSAC, "loop" LoopAEQSAC. The policy is
    updated once per step (policy_frequency = G) unless `fields` say otherwise."""

    def __init__(self, impl, num_q, utd_ratio, device, seed, prefill, buffer_size, script=aeq_sac, **fields):
        fields.setdefault("policy_frequency", utd_ratio)
        super().__init__(script, script.AEQSAC if impl == "ensemble" else LoopAEQSAC, num_q, device, seed, prefill,
                         buffer_size, utd_ratio=utd_ratio, **fields)

    def act(self, obs):
        return self.agent.actor.get_action(obs)[0][0].cpu().numpy()

    def learn(self):
        args = self.args
        sac_learning_step(self.agent, self.rb, args.batch_size, args.utd_ratio, args.policy_frequency)


# each script's runner and the Args fields it takes after num_q (aeq_repro/estimate.py measures a sweep's runs so)
RUNNERS = {"aeq_td3": (TD3Runner, ("q_target",)), "aeq_sac": (SACRunner, ("utd_ratio",))}


def matmul_flops(fn):
    """The matmul FLOPs (mm, addmm, bmm, baddbmm; 2 per multiply-add) that fn() runs, by torch.utils.flop_counter."""
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


class BmmPeak:
    """The fp32 matmul peak a step is measured against: GFLOP/s of a bare bmm on the shapes of the ensemble's
    hidden layer, [N, B, hidden] x [N, hidden, hidden], the step's largest matmul."""

    def __init__(self, num_q, device, batch=256, hidden=256, gflop_per_call=10.0):
        self.a = torch.randn(num_q, batch, hidden, device=device)
        self.w = torch.randn(num_q, hidden, hidden, device=device)
        self.out = torch.empty(num_q, batch, hidden, device=device)
        self.flops = 2 * num_q * batch * hidden * hidden
        self.calls = max(1, round(gflop_per_call * 1e9 / self.flops))  # about 0.1 s per round at 100 GFLOP/s
        self.device = torch.device(device)

    def __call__(self):
        sync(self.device)
        start = clock()
        for _ in range(self.calls):
            torch.bmm(self.a, self.w, out=self.out)
        sync(self.device)
        return self.calls * self.flops / (clock() - start) / 1e9


def roofline(sps_rounds, flops_per_step, peak_rounds):
    """Steps/s against the limit of doing nothing but the step's matmuls at the bmm peak, each round against the
    peak of the same round (the load of a shared machine moves both), then the median over rounds."""
    limits = [peak * 1e9 / flops_per_step for peak in peak_rounds]
    return {"fraction_of_limit": statistics.median(s / lim for s, lim in zip(sps_rounds, limits)),
            "ms_outside_matmuls": statistics.median(1e3 / s - 1e3 / lim for s, lim in zip(sps_rounds, limits))}


def print_roofline(rows):
    print("\nRoofline per environment step (TD3: one update; SAC: G updates): the matmul FLOPs (torch.utils."
          "flop_counter over the ensemble's steps), a bare bmm on [N, 256, 256] x [N, 256, 256] timed in the same "
          "rounds, and the limit: the steps/s of nothing but those FLOPs at that rate (fractions and times: each "
          "round against its own bmm rate, median over rounds; bmm GFLOP/s and limit: medians).\n")
    print("| configuration | matmul GFLOP/step | bmm GFLOP/s | limit steps/s | ensemble: % of limit | "
          "ensemble: ms/step outside matmuls | loop: % of limit | loop: ms/step outside matmuls |")
    print("|---|---|---|---|---|---|---|---|")
    for name, row in rows:
        e, lp = row["ensemble_roofline"], row["loop_roofline"]
        print(f"| {name} | {row['matmul_gflop_per_step']:.3f} | {row['bmm_peak_gflops']:.0f} | "
              f"{row['limit_sps']:.2f} | "
              f"{100 * e['fraction_of_limit']:.0f}% | {e['ms_outside_matmuls']:.1f} | "
              f"{100 * lp['fraction_of_limit']:.0f}% | {lp['ms_outside_matmuls']:.1f} |")


def td3_target(num_q):
    """N = 2 is TD3 itself (clipped double Q, the min of two); larger ensembles use AEQ's target."""
    return "min" if num_q == 2 else "aeq"


def interleaved(funcs, rounds, warmup, progress=False):
    """Calls each of `funcs` (a dict) once per round, in its order and reversed every other round; returns each
    one's results after `warmup` uncounted rounds, a list under the same key."""
    results = {key: [] for key in funcs}
    order = list(funcs)
    for r in range(warmup + rounds):
        for key in order if r % 2 == 0 else order[::-1]:
            value = funcs[key]()
            if r >= warmup:
                results[key].append(value)
        if progress:
            print(f"  round {r + 1}/{warmup + rounds}{' (warm-up)' if r < warmup else ''}: "
                  + ", ".join(f"{v[-1]:.1f}" if v else "-" for v in results.values()), file=sys.stderr, flush=True)
    return results


def sample_full_max(rb: ReplayBuffer, batch_size):
    """For comparison: rb.sample plus the max over all stored counts that the authors' code takes each call."""
    batch = rb.sample(batch_size)
    rb.max_count = torch.maximum(rb.max_count, rb.counts[: rb.size].max())  # O(size)
    return batch


def filled_buffer(capacity, size, obs_dim, act_dim, device, seed):
    rb = ReplayBuffer(capacity, obs_dim, act_dim, device)
    # benchmark setup only: write random transitions straight into the storage and set size/ptr, instead of
    # `size` calls to add(); sample() reads nothing else
    g = torch.Generator().manual_seed(seed)
    rb.storage[:size] = torch.randn(size, rb.storage.shape[1], generator=g).to(device)
    rb.dones[:size] = (torch.rand(size, 1, generator=g) < 0.01).float().to(device)
    rb.size, rb.ptr = size, size % capacity
    return rb


def time_calls(fn, calls, device):
    start = clock()
    for _ in range(calls):
        fn()
    sync(device)
    return (clock() - start) / calls * 1e6  # microseconds per call, by the --clock chosen


def bench_sample(args, device):
    """Median microseconds per call of rb.sample(256) (and optionally the O(size) variant) on capacity-1e6
    buffers (HalfCheetah's shapes) holding SAMPLE_SIZES transitions, all timed in interleaved rounds."""
    buffers = {n: filled_buffer(SAMPLE_CAPACITY, n, 17, 6, device, i) for i, n in enumerate(SAMPLE_SIZES)}
    methods = {"ReplayBuffer.sample(256)": ReplayBuffer.sample}
    if args.sample_full_max:
        methods["sample with max over all stored counts, O(size)"] = sample_full_max
    funcs = {(name, n): lambda fn=fn, rb=rb: time_calls(lambda: fn(rb, 256), args.sample_calls, device)
             for name, fn in methods.items() for n, rb in buffers.items()}
    us = interleaved(funcs, args.sample_rounds, warmup=1)
    return [{"method": name, "us": {n: statistics.median(us[name, n]) for n in buffers}} for name in methods]


def machine():
    return (f"{platform.system()} {platform.machine()} {platform.processor() or ''}".strip()
            + f", {os.cpu_count()} CPU cores, torch {torch.__version__}, {torch.get_num_threads()} torch threads")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=100, help="learning-phase steps per variant per round")
    p.add_argument("--rounds", type=int, default=5, help="timed rounds (after one warm-up round)")
    p.add_argument("--num-q", type=int, nargs="+", default=[2, 10], help="ensemble sizes N")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--sac-num-q", type=int, nargs="*", default=[10],
                   help="AEQ-SAC ensemble sizes N (none: skip AEQ-SAC)")
    p.add_argument("--sac-utd", type=int, default=20, help="AEQ-SAC's G, critic updates per environment step")
    p.add_argument("--sac-steps", type=int, default=5, help="AEQ-SAC environment steps per variant per round")
    p.add_argument("--prefill", type=int, default=5000, help="random transitions stored before timing")
    p.add_argument("--buffer-size", type=int, default=1_000_000)
    p.add_argument("--sample-calls", type=int, default=500, help="rb.sample(256) calls per round")
    p.add_argument("--sample-rounds", type=int, default=7)
    p.add_argument("--no-sample-full-max", dest="sample_full_max", action="store_false",
                   help="skip the O(size) max-count comparison row")
    p.add_argument("--compile", nargs="?", const="default", default=None, metavar="MODE",
                   help="also time the ensemble with its update functions under torch.compile(mode=MODE)")
    # on a 2-core machine shared with other jobs, torch's 2 OpenMP threads stall at every op's barrier
    # whenever the other core is busy and the timings swing by 3x: use --threads 1 there
    p.add_argument("--threads", type=int, default=0,
                   help="torch.set_num_threads; 0 (default): torch's own choice, as in training; 1 on a busy machine")
    p.add_argument("--clock", choices=sorted(CLOCK), default="wall",
                   help="time by the wall clock, or by this process's CPU time (steadier beside other jobs)")
    p.add_argument("--against", metavar="REV", help="also time the ensemble rows of the scripts at this git revision "
                   "in the same interleaved rounds (a refactor's old code against the new)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    args = p.parse_args(argv)
    args.num_q, args.sac_num_q = list(dict.fromkeys(args.num_q)), list(dict.fromkeys(args.sac_num_q))  # once each
    against_hash = None
    if args.against is not None:  # timed as its hash: any spelling git takes (HEAD~1, a tag) names a module
        found = subprocess.run(["git", "rev-parse", "--verify", "--quiet", f"{args.against}^{{commit}}"],
                               cwd=os.path.dirname(os.path.abspath(__file__)), capture_output=True, text=True)
        if found.returncode != 0:
            p.error(f"--against {args.against}: not a git revision of this repository")
        against_hash = found.stdout.strip()[:12]
    global clock
    clock = CLOCK[args.clock]
    device = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)

    print(f"machine: {machine()}, device {device}")
    checks = []  # the largest differences the agreement checks found, written to the JSON
    for n in args.num_q:  # the ratio must compare equal work: raises if the two disagree
        diffs = compare_updates(num_q=n, q_target=td3_target(n), device=device)
        checks.append({"agent": "td3", "num_q": n, "q_target": td3_target(n), "diffs": diffs})
    print(f"check: LoopAEQTD3 and AEQTD3 agree (targets, losses, weights after one update) for N in {args.num_q}")

    for n in args.sac_num_q:
        q_target = "aeq" if n > 1 else "mean"
        diffs = compare_sac_updates(num_q=n, q_target=q_target, device=device)
        checks.append({"agent": "sac", "num_q": n, "q_target": q_target, "diffs": diffs})
    if args.sac_num_q:
        print(f"check: LoopAEQSAC and AEQSAC agree (statistics, weights after 3 updates) for N in {args.sac_num_q}")

    old = scripts_at(against_hash) if against_hash else None
    runners = {}  # (agent, N) -> its variants by name, in the order each round runs them
    flops = {}  # (agent, N) -> the matmul FLOPs of one environment step, counted over the ensemble's steps
    for n in args.num_q:
        make = functools.partial(TD3Runner, num_q=n, q_target=td3_target(n), device=device, seed=args.seed,
                                 prefill=args.prefill, buffer_size=args.buffer_size)
        variants = runners["td3", n] = {"ensemble": make("ensemble"), "loop": make("loop")}
        if args.compile:
            variants["compiled"] = make("ensemble", compile_mode=args.compile)
        if old:
            variants["old"] = make("ensemble", script=old["aeq_td3"])
        # per step, averaged over the policy_frequency = 2 steps of which one updates the actor and targets
        flops["td3", n] = matmul_flops(lambda: variants["ensemble"].run(2)) / 2
    for n in args.sac_num_q:
        make = functools.partial(SACRunner, num_q=n, utd_ratio=args.sac_utd, device=device, seed=args.seed,
                                 prefill=args.prefill, buffer_size=args.buffer_size)
        variants = runners["sac", n] = {"ensemble": make("ensemble"), "loop": make("loop")}
        if old:
            variants["old"] = make("ensemble", script=old["aeq_sac"])
        flops["sac", n] = matmul_flops(lambda: variants["ensemble"].run(1))
    steps = {"td3": args.steps, "sac": args.sac_steps}
    funcs = {(agent, n, variant): functools.partial(runner.run, steps[agent])
             for (agent, n), variants in runners.items() for variant, runner in variants.items()}
    funcs.update({("bmm", n, "peak"): BmmPeak(n, device) for n in [*args.num_q, *args.sac_num_q]})
    shown = {"compiled": f"ensemble+compile({args.compile})", "old": f"ensemble@{args.against}",
             "peak": "bmm GFLOP/s"}
    names = [("sac-" if agent == "sac" else "") + shown.get(variant, variant) + f" N={n}"
             for agent, n, variant in funcs]
    t0 = time.perf_counter()
    print("steps/s per round, in the order " + ", ".join(names), file=sys.stderr)
    measured = interleaved(funcs, args.rounds, warmup=1, progress=True)
    elapsed = time.perf_counter() - t0

    def config_row(agent, n, **fields):
        """A table row's numbers, built from the variants' per-round steps/s by name."""
        sps = {variant: measured[agent, n, variant] for variant in runners[agent, n]}
        med = {variant: statistics.median(rounds) for variant, rounds in sps.items()}
        peak_all, step_flops = measured["bmm", n, "peak"], flops[agent, n]
        peak = statistics.median(peak_all)
        row = {"num_q": n, "ensemble_sps": med["ensemble"], "loop_sps": med["loop"],
               "ratio": med["ensemble"] / med["loop"], "ensemble_all": sps["ensemble"], "loop_all": sps["loop"],
               "matmul_gflop_per_step": step_flops / 1e9, "bmm_peak_gflops": peak, "bmm_peak_all": peak_all,
               "limit_sps": peak * 1e9 / step_flops,
               "ensemble_roofline": roofline(sps["ensemble"], step_flops, peak_all),
               "loop_roofline": roofline(sps["loop"], step_flops, peak_all), **fields}
        if "compiled" in sps:
            row.update(compiled_sps=med["compiled"], compiled_ratio=med["compiled"] / med["ensemble"],
                       compiled_all=sps["compiled"])
        if "old" in sps:
            row.update(old_sps=med["old"], old_ratio=med["ensemble"] / med["old"], old_all=sps["old"])
        return row

    results = {"machine": machine(), "device": str(device), "steps": args.steps, "rounds": args.rounds,
               "checks": checks, "sps": [], "sac": [], "sample": []}
    print(f"\nmachine: {machine()}, {elapsed:.0f} s of interleaved rounds")
    if args.num_q:
        print(f"\nAEQ-TD3: learning-phase steps/s on {ENV_ID} (act + env step + sample(256) + critic update, actor and "
              f"target update every 2nd step; N = 2 with TD3's min target, else aeq), median of {args.rounds} "
              f"interleaved rounds of {args.steps} steps after {args.prefill} random prefill steps:\n")
        head = ("| N | ensemble SPS | loop SPS | ensemble / loop |"
                + (" compiled SPS | compiled / ensemble |" if args.compile else "")
                + (f" ensemble@{args.against} SPS | ensemble / ensemble@{args.against} |" if old else ""))
        print(head)
        print("|" + "---|" * (head.count("|") - 1))
    for n in args.num_q:
        row = config_row("td3", n, q_target=td3_target(n))
        line = f"| {n} | {row['ensemble_sps']:.0f} | {row['loop_sps']:.0f} | {row['ratio']:.2f}x |"
        if args.compile:
            line += f" {row['compiled_sps']:.0f} | {row['compiled_ratio']:.2f}x |"
        if old:
            line += f" {row['old_sps']:.0f} | {row['old_ratio']:.2f}x |"
        print(line)
        results["sps"].append(row)
    if args.sac_num_q:
        print(f"\nAEQ-SAC: learning-phase environment steps/s on {ENV_ID} (act + env step + G = {args.sac_utd} x "
              f"(sample(256) + critic update + target update), policy and alpha at the last), median of {args.rounds} "
              f"interleaved rounds of {args.sac_steps} environment steps:\n")
        print("| N | G | ensemble env steps/s | loop env steps/s | ensemble / loop |"
              + (f" ensemble@{args.against} | ensemble / ensemble@{args.against} |" if old else ""))
        print("|---|---|---|---|---|" + ("---|---|" if old else ""))
    for n in args.sac_num_q:
        row = config_row("sac", n, utd_ratio=args.sac_utd)
        line = f"| {n} | {args.sac_utd} | {row['ensemble_sps']:.2f} | {row['loop_sps']:.2f} | {row['ratio']:.2f}x |"
        if old:
            line += f" {row['old_sps']:.2f} | {row['old_ratio']:.2f}x |"
        print(line)
        results["sac"].append(row)
    print_roofline([(f"TD3 N={row['num_q']}", row) for row in results["sps"]]
                   + [(f"SAC N={row['num_q']} G={row['utd_ratio']}", row) for row in results["sac"]])

    if args.sample_rounds > 0:
        rows = bench_sample(args, device)
        print(f"\nrb.sample(256) on a capacity-1e6 buffer holding 1e6, 1e5 or 1e4 transitions, median microseconds "
              f"per call of {args.sample_rounds} interleaved rounds of {args.sample_calls} calls:\n")
        print("| sample | 1e6 stored (us) | 1e5 stored (us) | 1e4 stored (us) | 1e6 / 1e4 |")
        print("|---|---|---|---|---|")
        for row in rows:
            us = row["us"]
            row["ratio"] = us[SAMPLE_SIZES[0]] / us[SAMPLE_SIZES[-1]]
            print(f"| {row['method']} | " + " | ".join(f"{us[n]:.1f}" for n in SAMPLE_SIZES) + f" | {row['ratio']:.2f}x |")
        results["sample"] = rows
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return results


if __name__ == "__main__":
    main()

"""The critics' estimation bias (Section 5.4, Figs. 6-7): the ensemble's Q estimate minus a Monte-Carlo return.

Two settings, one per script: TD3's (`RestoredStateBiasMeter`: replayed states restored exactly in the meter's
own simulators, the deterministic policy rolled out from each) and REDQ's, which the SAC experiments use
(`FreshEpisodeBiasMeter`: fresh episodes of the stochastic policy, soft returns-to-go). Each meter draws from its
own generator and its own envs, so measuring never changes the run it measures.
"""
import math

import gymnasium as gym
import numpy as np
import torch

from aeq_utils.atomic_files import CsvLog
from aeq_utils.run_folder import BIAS_COLUMNS
from aeq_utils.sim_state import set_sim_state

BIAS_SEED_OFFSET = 200  # the meter's generator is seeded with the run's seed + this
BIAS_HORIZON = 1000  # TD3's bias rollouts: until termination or this many steps (gamma^1000 < 5e-5)
BIAS_STATES_PER_EPISODE = 350  # REDQ's bias setting (n_mc_cutoff): the first 350 states of each episode
BIAS_MAX_EPISODE_STEPS = 1000  # REDQ's max_ep_len: the episodes run on until termination or this many steps


def bias_statistics(q, returns):
    """The bias.csv row (without the step) from each state's Q estimate and Monte-Carlo return."""
    bias = q - returns
    normalized = bias / np.maximum(np.abs(returns), 10.0)  # REDQ's normalisation, per state
    # population standard deviations over the measured states, as REDQ's logger reports them
    return {"q_mean": q.mean(), "mc_return_mean": returns.mean(), "bias_mean": bias.mean(), "bias_std": bias.std(),
            "normalized_bias_mean": normalized.mean(), "normalized_bias_std": normalized.std()}


class _BiasMeter:
    """What both settings share: the generator, the CSV, TensorBoard, the last measurement, the checkpoint."""

    def __init__(self, num_states, gamma, seed, path):
        self.num_states, self.gamma = num_states, gamma
        self.generator = torch.Generator().manual_seed(seed)
        self.measurements, self.last = 0, (None, {})  # the last (global_step, statistics)
        self.log = CsvLog(path, BIAS_COLUMNS)
        self.envs = []

    def record(self, global_step, agent, rb, writer):
        stats = bias_statistics(*self.measure(agent, rb))
        self.log.write([{"global_step": global_step, **stats}])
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
        for env in self.envs:
            env.close()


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


class RestoredStateBiasMeter(_BiasMeter):
    """TD3's setting. States s drawn uniformly from the replay buffer (not counted as replays) are restored
    exactly in the meter's own simulators; from each, the current deterministic policy acts until termination or
    `horizon` steps, and the discounted return is the true Q(s, pi(s)) (the critics bootstrap through truncation,
    so the time limit is ignored). bias = the ensemble mean Q(s, pi(s)) - that return. (The authors' code
    restores the state stored after the step, that of s', while it evaluates Q at s, and draws with its counting
    sample().) The buffer must store simulator states (ReplayBuffer's sim_state_dim).
    """

    def __init__(self, env_id, num_states, gamma, seed, path, horizon=BIAS_HORIZON):
        super().__init__(num_states, gamma, seed, path)
        self.envs = [gym.make(env_id) for _ in range(num_states)]  # made once, never the training or eval envs
        self.sims = [env.unwrapped for env in self.envs]
        self.horizon = horizon

    @torch.no_grad()
    def measure(self, agent, rb):
        """Returns each measured state's ensemble mean Q(s, pi(s)) and its discounted return (numpy [M])."""
        _, obs, sim_states = rb.sample_uncounted(self.num_states, self.generator)
        for sim, state in zip(self.sims, sim_states):
            set_sim_state(sim, state)
        q = agent.qf(obs, agent.actor(obs)).mean(dim=1).double().cpu().numpy()
        return q, discounted_returns(self.sims, agent.actor, obs, self.gamma, self.horizon)


def soft_returns_to_go(rewards, log_probs, alpha, gamma):
    """REDQ's Monte-Carlo soft Q of each step of one episode,
    G_t = r_t + gamma (G_{t+1} - alpha log pi(a_{t+1}|s_{t+1})), and G_T = r_T at its last step (no bootstrap, as
    REDQ, also when the episode was cut at its step limit)."""
    returns = np.empty(len(rewards))
    following = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        returns[t] = rewards[t] + gamma * following
        following = returns[t] - alpha * log_probs[t]  # what step t contributes to step t - 1's return
    return returns


@torch.no_grad()
def episode_rollouts(envs, policy, seeds, generators, keep, max_steps, device):
    """One fresh episode in each of `envs`, all stepped in lockstep with one batched `policy` call per step,
    each until it terminates, is truncated, or reaches `max_steps`.

    policy(obs [n, obs_dim], noise [n, act_dim]) -> (actions, log_probs); episode i resets with seeds[i] and
    takes its noise from generators[i] (so it does not depend on the other episodes). Returns, per episode,
    the observations and actions of its first `keep` steps and the rewards and log-probabilities of all its steps.
    """
    act_dim = envs[0].action_space.shape[0]
    obs = np.stack([env.reset(seed=seed)[0] for env, seed in zip(envs, seeds)])
    kept_obs, kept_actions = [[] for _ in envs], [[] for _ in envs]
    rewards, log_probs = [[] for _ in envs], [[] for _ in envs]
    active = np.arange(len(envs))
    for t in range(max_steps):
        noise = torch.stack([torch.randn(act_dim, generator=generators[i]) for i in active]).to(device)
        actions, log_prob = policy(torch.as_tensor(obs, dtype=torch.float32, device=device), noise)
        actions, log_prob = actions.cpu().numpy(), log_prob.double().cpu().numpy()
        alive = []
        for j, i in enumerate(active):
            if t < keep:
                kept_obs[i].append(obs[j].copy())  # obs[j] is overwritten below
                kept_actions[i].append(actions[j])
            next_obs, reward, terminated, truncated, _ = envs[i].step(actions[j])
            rewards[i].append(float(reward))
            log_probs[i].append(log_prob[j])
            if not (terminated or truncated):
                alive.append(j)
                obs[j] = next_obs
        if not alive:
            break
        active, obs = active[alive], obs[alive]
    return kept_obs, kept_actions, rewards, log_probs


class FreshEpisodeBiasMeter(_BiasMeter):
    """REDQ's setting, which the SAC experiments use. Fresh episodes of the current stochastic policy
    (agent.actor.get_action(obs, noise)) run in the meter's own envs until termination or 1000 steps; their first
    350 states, in episode order, until there are M, each with the discounted return-to-go with the entropy bonus
    (soft_returns_to_go, with the agent's current alpha, or a fixed `alpha` as REDQ's code) are the measured
    states. bias = the ensemble mean Q(s, a) of the action taken - that return. (REDQ keeps every state of the
    episode that passes M; this keeps exactly M.)
    """

    def __init__(self, env_id, num_states, gamma, seed, path, alpha=None):
        super().__init__(num_states, gamma, seed, path)
        self.env_id, self.alpha = env_id, alpha  # the envs are made as needed (at most M), then reused

    def _envs(self, n):
        while len(self.envs) < n:
            self.envs.append(gym.make(self.env_id))
        return self.envs[:n]

    @torch.no_grad()
    def measure(self, agent, rb=None):
        """Returns each measured state's ensemble mean Q(s, a) and its soft Monte-Carlo return (numpy [M])."""
        actor = agent.actor
        alpha = float(agent.alpha) if self.alpha is None else self.alpha
        device = actor.action_scale.device
        obs, actions, returns = [], [], []
        per_episode = BIAS_STATES_PER_EPISODE  # the states an episode gives, as the last round's episodes did
        while len(returns) < self.num_states:
            needed = self.num_states - len(returns)
            n = min(math.ceil(needed / per_episode), self.num_states)  # enough episodes, in one lockstep round
            seeds = torch.randint(2**31, (n,), generator=self.generator).tolist()
            generators = [torch.Generator().manual_seed(seed) for seed in seeds]
            rollouts = episode_rollouts(self._envs(n), lambda x, noise: actor.get_action(x, noise)[:2], seeds,
                                        generators, BIAS_STATES_PER_EPISODE, BIAS_MAX_EPISODE_STEPS, device)
            for episode_obs, episode_actions, rewards, log_probs in zip(*rollouts):
                obs += episode_obs
                actions += episode_actions
                returns += soft_returns_to_go(rewards, log_probs, alpha, self.gamma)[:BIAS_STATES_PER_EPISODE].tolist()
            per_episode = max(1, min(BIAS_STATES_PER_EPISODE, sum(len(o) for o in rollouts[0]) // n))
        m = self.num_states
        obs = torch.as_tensor(np.stack(obs[:m]), dtype=torch.float32, device=device)
        actions = torch.as_tensor(np.stack(actions[:m]), dtype=torch.float32, device=device)
        return agent.qf(obs, actions).mean(dim=1).double().cpu().numpy(), np.array(returns[:m])

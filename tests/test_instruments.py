"""The instruments of Sections 5.3-5.4: estimation bias (bias.csv) and tracked familiarity (familiarity.csv).

Shared checks (bias statistics, tracking, flags, the instrumented run) run over every script in SCRIPTS.
The bias settings differ: TD3's restores replayed states in simulators (the `td3` fixture), SAC's (REDQ's)
rolls out fresh episodes (the `sac` fixture).
"""
import csv
import importlib
import importlib.util
from pathlib import Path

from types import SimpleNamespace

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from aeq_utils import bias as bias_meters, instruments, run_folder
from aeq_utils.sim_state import set_sim_state, sim_state_size
from conftest import F64_TOL, MLP_F32_TOL, run_main


@pytest.fixture(scope="module")
def sac():
    return importlib.import_module("aeq_sac")


def read_csv(path):
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], rows[1:]


class RecordSteps(gym.Wrapper):
    """Keeps every float64 observation and reward env.step returns, before the buffer casts them."""

    def __init__(self, env):
        super().__init__(env)
        self.next_obs, self.rewards = [], []

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.next_obs.append(np.array(obs))
        self.rewards.append(reward)
        return obs, reward, terminated, truncated, info


def collect(algo, env_id, steps, seed=0):
    """`steps` random-action transitions stored by step_env (episodes end and reset in between)."""
    env = gym.wrappers.RecordEpisodeStatistics(RecordSteps(gym.make(env_id)))  # as make_env's envs
    rb = algo.ReplayBuffer(steps, *env.observation_space.shape, *env.action_space.shape,
                           sim_state_dim=sim_state_size(env))
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    for _ in range(steps):
        obs, _ = algo.step_env(env, obs, env.action_space.sample(), rb)
    return env.env, rb


@pytest.mark.parametrize("env_id", ["Hopper-v5", "HalfCheetah-v5"])
def test_restored_state_reproduces_the_stored_next_observation_exactly(td3, env_id):
    # Hopper terminates within ~20-40 random steps, so 300 steps cover many resets and episode starts
    algo = td3
    env, rb = collect(algo, env_id, 300)
    sim = gym.make(env_id).unwrapped
    for i in range(len(rb)):
        set_sim_state(sim, rb.sim_states[i])
        next_obs, reward, *_ = sim.step(rb.actions[i].numpy())
        np.testing.assert_array_equal(next_obs, env.next_obs[i], err_msg=f"transition {i}")
        assert reward == env.rewards[i]
        # the observation of the restored state is the stored one (the buffer keeps float32)
        set_sim_state(sim, rb.sim_states[i])
        np.testing.assert_array_equal(sim._get_obs().astype(np.float32), rb.obs[i].numpy())


class ConstantReward:
    """An unwrapped-style env: reward 2 per step, terminates after `length` steps; obs = [steps taken]."""

    def __init__(self, length):
        self.length, self.t = length, 0

    def step(self, action):
        self.t += 1
        return np.array([self.t], dtype=np.float64), 2.0, self.t >= self.length, False, {}


def test_mc_return_matches_hand_computation_and_batches_the_policy():
    gamma, horizon = 0.9, 6
    lengths = [1, 3, 6, 10]  # the last runs into the horizon
    sims = [ConstantReward(n) for n in lengths]
    batch_sizes = []

    def policy(obs):
        batch_sizes.append(len(obs))
        return torch.zeros(len(obs), 1)

    returns = bias_meters.discounted_returns(sims, policy, torch.zeros(len(sims), 1), gamma, horizon)
    expected = [sum(2.0 * gamma**t for t in range(min(n, horizon))) for n in lengths]
    np.testing.assert_allclose(returns, expected, rtol=F64_TOL)
    # one policy call per step, for all simulators still running
    assert batch_sizes == [4, 3, 3, 2, 2, 2]
    assert [sim.t for sim in sims] == [1, 3, 6, 6]


def test_batched_rollout_equals_one_state_at_a_time(td3):
    algo = td3
    env, rb = collect(algo, "Hopper-v5", 200, seed=1)
    picks = [0, 17, 60, 61, 123, 199]

    def policy(obs):  # elementwise, so batching cannot change its output
        return torch.tanh(obs[:, 2:5] * 3.0)

    def restored():
        sims = [gym.make("Hopper-v5").unwrapped for _ in picks]
        for sim, i in zip(sims, picks):
            set_sim_state(sim, rb.sim_states[i])
        return sims

    obs = rb.obs[picks]
    batched = bias_meters.discounted_returns(restored(), policy, obs, 0.99, 300)
    single = [bias_meters.discounted_returns([sim], policy, obs[j:j + 1], 0.99, 300)[0] for j, sim in enumerate(restored())]
    np.testing.assert_array_equal(batched, single)
    assert len(set(batched.tolist())) == len(picks)  # the states really differ


def test_bias_statistics_by_hand():
    q = np.array([10.0, -5.0, 3.0, 40.0])
    returns = np.array([5.0, -20.0, 0.0, 50.0])
    stats = bias_meters.bias_statistics(q, returns)
    bias = np.array([5.0, 15.0, 3.0, -10.0])
    normalized = bias / np.array([10.0, 20.0, 10.0, 50.0])  # max(|return|, 10)
    assert list(stats) == list(run_folder.BIAS_COLUMNS[1:])
    np.testing.assert_allclose([stats["q_mean"], stats["mc_return_mean"], stats["bias_mean"], stats["bias_std"]],
                               [q.mean(), returns.mean(), bias.mean(), bias.std()])
    np.testing.assert_allclose([stats["normalized_bias_mean"], stats["normalized_bias_std"]],
                               [normalized.mean(), normalized.std()])


def restore_by_hand(sim, state):
    """The stored simulator state written field by field into a fresh simulator (not through mj_setState)."""
    m, d = sim.model, sim.data
    sizes = [("qpos", m.nq), ("qvel", m.nv), ("act", m.na), ("qacc_warmstart", m.nv)]  # mjSTATE_* order
    offset = 0
    for name, size in sizes:
        getattr(d, name)[:] = state[offset:offset + size]
        offset += size
    assert offset == len(state)
    mujoco.mj_forward(m, d)


def rollout_by_hand(sim, actor, obs, gamma, horizon):
    """One state's discounted return, one action at a time."""
    ret, discount = 0.0, 1.0
    for _ in range(horizon):
        with torch.no_grad():
            action = actor(torch.as_tensor(obs, dtype=torch.float32)[None])[0].numpy()
        obs, reward, terminated, _, _ = sim.step(action)
        ret += discount * reward
        discount *= gamma
        if terminated:
            break
    return ret


def test_bias_meter_measures_without_touching_the_run(td3, tmp_path):
    torch.manual_seed(0)
    env, rb = collect(td3, "Hopper-v5", 150)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    agent = SimpleNamespace(actor=td3.Actor(obs_dim, act_dim, env.action_space.low, env.action_space.high),
                            qf=td3.CriticEnsemble(3, obs_dim, act_dim))
    for _ in range(5):
        rb.sample(16)
    counts, c_max = rb.counts.clone(), rb.max_count.clone()
    meter = bias_meters.RestoredStateBiasMeter("Hopper-v5", 8, 0.99, seed=5, path=tmp_path / "bias.csv")
    saved = meter.state_dict()
    torch_state, np_state = torch.get_rng_state(), np.random.get_state()
    q, returns = meter.measure(agent, rb)
    # a measurement is not a replay, and draws from its own generator only
    assert torch.equal(rb.counts, counts) and torch.equal(rb.max_count, c_max)
    assert torch.equal(torch.get_rng_state(), torch_state)
    assert all(np.array_equal(a, b) for a, b in zip(np.random.get_state(), np_state))
    # the states the saved generator draws, each restored by hand in a fresh simulator and rolled out alone with
    # the deterministic policy, give the meter's Q and returns
    idx = torch.randint(rb.size, (8,), generator=torch.Generator().set_state(saved["generator"]))
    expected_q, expected_returns = [], []
    for i in idx.tolist():
        sim = gym.make("Hopper-v5").unwrapped
        sim.reset(seed=0)
        restore_by_hand(sim, rb.sim_states[i])
        obs = rb.obs[i].numpy()
        with torch.no_grad():
            o = torch.as_tensor(obs)[None]
            expected_q.append(agent.qf(o, agent.actor(o)).mean().item())
        expected_returns.append(rollout_by_hand(sim, agent.actor, obs, 0.99, 1000))
    # the meter's batched forward against one state at a time: a float32 MLP's rounding in another order
    np.testing.assert_allclose(q, expected_q, rtol=MLP_F32_TOL, atol=MLP_F32_TOL * np.abs(expected_q).max())
    # the actions agree to that rounding, and these short episodes of an untrained Hopper (it falls) keep it
    # from growing beyond it
    np.testing.assert_allclose(returns, expected_returns, rtol=MLP_F32_TOL)
    assert len(set(np.round(returns, 6))) > 1  # different states, different returns
    # a meter loaded with the saved state repeats the measurement
    other = bias_meters.RestoredStateBiasMeter("Hopper-v5", 8, 0.99, seed=99, path=tmp_path / "other.csv")
    other.load_state_dict(saved)
    np.testing.assert_array_equal(other.measure(agent, rb)[1], returns)
    meter.close()
    other.close()


class ConstantRewardEnv(gym.Env):
    """Reward 2 per step; episode k (counted over resets with seed k) terminates after LENGTHS[k] steps."""
    observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    LENGTHS = {0: 1, 1: 3, 2: 6, 3: 10}

    def reset(self, seed=None, options=None):
        self.length, self.t = self.LENGTHS[seed], 0
        return np.array([0.0]), {}

    def step(self, action):
        self.t += 1
        return np.array([float(self.t)]), 2.0, self.t >= self.length, False, {}


def test_soft_returns_to_go_by_hand(sac):
    # G_t = r_t + gamma (G_{t+1} - alpha log pi_{t+1}), G_last = r_last
    rewards, log_probs, alpha, gamma = [1.0, 2.0, 3.0], [-0.5, 0.25, 1.0], 0.2, 0.9
    g2 = 3.0
    g1 = 2.0 + gamma * (g2 - alpha * 1.0)
    g0 = 1.0 + gamma * (g1 - alpha * 0.25)
    np.testing.assert_allclose(bias_meters.soft_returns_to_go(rewards, log_probs, alpha, gamma), [g0, g1, g2], rtol=F64_TOL)
    # without the entropy bonus it is the plain discounted return-to-go
    np.testing.assert_allclose(bias_meters.soft_returns_to_go([2.0] * 4, [7.0] * 4, 0.0, 0.5), [3.75, 3.5, 3.0, 2.0])


def test_episode_rollouts_keep_the_first_steps_and_batch_the_policy(sac):
    envs = [ConstantRewardEnv() for _ in range(4)]
    batch_sizes = []

    def policy(obs, noise):
        batch_sizes.append(len(obs))
        return noise.clamp(-1, 1), torch.full((len(obs),), -0.5)

    gens = [torch.Generator().manual_seed(i) for i in range(4)]
    obs, actions, rewards, log_probs = bias_meters.episode_rollouts(envs, policy, [0, 1, 2, 3], gens, keep=4, max_steps=8,
                                                            device="cpu")
    assert [len(r) for r in rewards] == [1, 3, 6, 8]  # terminated, or cut at max_steps
    assert [len(o) for o in obs] == [1, 3, 4, 4] and [len(a) for a in actions] == [1, 3, 4, 4]
    assert [o[-1][0] for o in obs] == [0.0, 2.0, 3.0, 3.0]  # each kept obs is the one its action was taken at
    assert batch_sizes == [4, 3, 3, 2, 2, 2, 1, 1]  # one policy call per step, for every episode still running
    assert rewards[1] == [2.0] * 3 and log_probs[1] == [-0.5] * 3


def test_sac_batched_episodes_equal_one_at_a_time(sac):
    def policy(obs, noise):  # elementwise, so batching cannot change its output
        return torch.tanh(obs[:, 2:5] * 3.0 + noise), noise.sum(dim=1)

    def run(seeds):
        envs = [gym.make("Hopper-v5") for _ in seeds]
        gens = [torch.Generator().manual_seed(s) for s in seeds]
        return bias_meters.episode_rollouts(envs, policy, seeds, gens, keep=350, max_steps=400, device="cpu")

    seeds = [3, 4, 5, 6]
    batched = run(seeds)
    for j, seed in enumerate(seeds):
        single = run([seed])
        for part_batched, part_single in zip(batched, single):
            np.testing.assert_array_equal(np.array(part_batched[j]), np.array(part_single[0]))
    assert len({len(r) for r in batched[2]}) > 1  # the episodes end at different steps


def test_sac_bias_meter_measures_without_touching_the_run(sac, tmp_path):
    torch.manual_seed(0)
    agent = SimpleNamespace(actor=sac.Actor(11, 3, -np.ones(3, dtype=np.float32), np.ones(3, dtype=np.float32)),
                            qf=sac.CriticEnsemble(3, 11, 3), alpha=0.3)
    meter = bias_meters.FreshEpisodeBiasMeter("Hopper-v5", 40, 0.99, seed=5, path=tmp_path / "bias.csv")
    saved = meter.state_dict()
    torch_state, np_state = torch.get_rng_state(), np.random.get_state()
    q, returns = meter.measure(agent)
    assert q.shape == returns.shape == (40,) and np.isfinite(q).all() and np.isfinite(returns).all()
    assert torch.equal(torch.get_rng_state(), torch_state)
    assert all(np.array_equal(a, b) for a, b in zip(np.random.get_state(), np_state))
    # the next measurement continues the generator; a meter loaded with the saved state repeats this one
    assert not np.array_equal(meter.measure(agent)[1], returns)
    other = bias_meters.FreshEpisodeBiasMeter("Hopper-v5", 40, 0.99, seed=99, path=tmp_path / "other.csv")
    other.load_state_dict(saved)
    q2, returns2 = other.measure(agent)
    np.testing.assert_array_equal(returns2, returns)
    np.testing.assert_array_equal(q2, q)
    # the entropy bonus enters the returns: alpha 0 gives other numbers from the same episodes
    other.load_state_dict(saved)
    agent.alpha = 0.0
    assert not np.allclose(other.measure(agent)[1], returns)
    meter.close()
    other.close()


@settings(max_examples=25, deadline=None)
@given(capacity=st.integers(2, 12), batch=st.integers(1, 8), steps=st.integers(1, 60),
       tracked=st.lists(st.integers(0, 11), min_size=1, max_size=4), seed=st.integers(0, 2**16))
def test_tracked_counts_never_decrease_while_a_transition_lives(algo, tmp_path_factory, capacity, batch, steps,
                                                                 tracked, seed):
    """Whatever the sizes: per (slot, transition) the count never falls, F is (count - 1) / c_max (0 at count 0),
    a slot's transition is index + k * capacity, and a refilled slot starts a new transition."""
    tracked = [i % capacity for i in tracked]
    path = tmp_path_factory.mktemp("track") / "familiarity.csv"
    torch.manual_seed(seed)
    rb = algo.ReplayBuffer(capacity, 1, 1)
    tracker = instruments.FamiliarityTracker(tracked, path)
    c_max = {}
    for t in range(steps):
        rb.add(np.array([t]), np.array([0.0]), 0.0, np.array([t + 1]), False)
        rb.sample(batch)
        tracker.record(t + 1, rb)
        c_max[t + 1] = int(rb.max_count)
    header, rows = read_csv(path)
    assert header == list(run_folder.FAMILIARITY_COLUMNS)
    last = {}
    for step, index, transition, count, familiarity in rows:
        step, index, transition, count = int(step), int(index), int(transition), int(count)
        assert index in tracked and transition % capacity == index and transition < step
        assert transition == index + (step - 1 - index) // capacity * capacity  # the newest add into the slot
        if index in last and last[index][0] == transition:
            assert count >= last[index][1]
        elif index in last:
            assert transition > last[index][0]  # refilled: a new transition
        last[index] = (transition, count)
        assert float(familiarity) == pytest.approx((count - 1) / c_max[step] if count else 0.0)
        assert 0 <= float(familiarity) < 1
    # every tracked slot appears from the step its first transition was stored
    assert {int(r[1]) for r in rows} == {i for i in tracked if i < steps}


BAD_INSTRUMENT_FLAGS = [
    (["--bias-eval-frequency", "-5"], "--bias-eval-frequency"),
    (["--bias-eval-frequency", "100", "--bias-eval-states", "0"], "--bias-eval-states"),
    (["--bias-eval-frequency", "5000"], "--bias-eval-frequency"),  # beyond --total-timesteps: never measured
    (["--track-indices", "1000"], "--track-indices"),  # --buffer-size 1000
    (["--track-indices", "-1"], "--track-indices"),
    (["--track-indices", "3", "--track-frequency", "0"], "--track-frequency"),
    (["--env-id", "Pendulum-v1", "--bias-eval-frequency", "100"], "MuJoCo"),
]


@pytest.mark.parametrize("extra,needle", BAD_INSTRUMENT_FLAGS, ids=[" ".join(b[0]) for b in BAD_INSTRUMENT_FLAGS])
def test_bad_instrument_flags_fail_in_one_line_before_any_run_folder(algo, tiny_args, extra, needle, tmp_path):
    if needle == "MuJoCo" and algo.__name__ == "aeq_sac":
        pytest.skip("SAC's setting rolls out fresh episodes: it restores no simulator state, so any env will do")
    proc = run_main(algo, tiny_args + extra, tmp_path)
    message = proc.stderr.strip()
    assert proc.returncode == 1 and message.startswith("error: ") and needle in message and "\n" not in message, message
    assert not (tmp_path / "runs").exists()


INSTRUMENTS = ["--bias-eval-frequency", "100", "--bias-eval-states", "16", "--track-indices", "0", "150", "999",
               "--track-frequency", "50"]


# learning from step 50, so the bias measured at step 100 is of trained critics; an evaluation every 25 steps, so
# four evaluations come after it
LEARNING_STARTS, EVAL_EVERY = 50, 25


@pytest.fixture(scope="module")
def instrumented(algo, script_args, find_run_dir, tmp_path_factory):
    """The tiny run with and without every instrument, in this process."""
    cwds = {k: tmp_path_factory.mktemp(k) for k in ("plain", "measured")}
    base = script_args + ["--learning-starts", str(LEARNING_STARTS), "--eval-frequency", str(EVAL_EVERY)]
    procs = {k: run_main(algo, base + (INSTRUMENTS if k == "measured" else []), cwds[k]) for k in cwds}
    for k, proc in procs.items():
        assert proc.returncode == 0, f"{k} run failed:\n{proc.stdout}\n{proc.stderr}"
    return {k: find_run_dir(cwds[k]) for k in cwds}


def test_instruments_do_not_change_the_run(instrumented):
    plain = (instrumented["plain"] / "evaluations.csv").read_text()
    assert plain == (instrumented["measured"] / "evaluations.csv").read_text()
    # several evaluations after learning started and after a bias measurement (step 100) and tracked counts
    _, rows = read_csv(instrumented["measured"] / "evaluations.csv")
    assert [int(r[0]) for r in rows if int(r[0]) > 100] == [125, 150, 175, 200]
    _, measured = read_csv(instrumented["measured"] / "bias.csv")
    assert int(measured[0][0]) == 100 > LEARNING_STARTS
    assert not (instrumented["plain"] / "bias.csv").exists()
    assert not (instrumented["plain"] / "familiarity.csv").exists()


def test_instrumented_run_writes_bias_and_familiarity(algo, instrumented):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = instrumented["measured"]
    header, rows = read_csv(run / "bias.csv")
    assert header == list(run_folder.BIAS_COLUMNS)
    assert [int(r[0]) for r in rows] == [100, 200]  # --bias-eval-frequency 100, 200 steps
    values = np.array(rows, dtype=float)
    assert np.isfinite(values).all()
    np.testing.assert_allclose(values[:, 3], values[:, 1] - values[:, 2], rtol=F64_TOL, atol=F64_TOL)  # bias = Q - return
    header, rows = read_csv(run / "familiarity.csv")
    assert header == list(run_folder.FAMILIARITY_COLUMNS)
    # slot 999 of the 1000-slot buffer is never filled in 200 steps; slot 150 from step 151 on
    assert sorted({(int(r[0]), int(r[1])) for r in rows}) == [(50, 0), (100, 0), (150, 0), (200, 0), (200, 150)]
    acc = EventAccumulator(str(run), size_guidance={"scalars": 0, "histograms": 0})
    acc.Reload()
    tags = acc.Tags()
    assert {f"bias/{c}" for c in run_folder.BIAS_COLUMNS[1:]} <= set(tags["scalars"])
    assert {"aeq/familiarity_p10", "aeq/familiarity_p50", "aeq/familiarity_p90"} <= set(tags["scalars"])
    assert "aeq/familiarity_batch" in tags["histograms"]
    p10, p90 = (np.array([e.value for e in acc.Scalars(f"aeq/familiarity_p{p}")]) for p in (10, 90))
    assert (0 <= p10).all() and (p10 <= p90).all() and (p90 < 1).all()


def test_bias_cost_benchmark_runs(tmp_path):
    from benchmarks.bias_cost import main

    result = main(["--states", "4", "--horizon", "5", "--train-steps", "3", "--rounds", "1", "--prefill", "300",
                   "--num-q", "2", "--threads", "1", "--device", "cpu", "--json", str(tmp_path / "cost.json")])
    for clock in ("wall", "cpu"):
        r = result[clock]
        assert r["measure_s"] > 0 and r["train_sps"] > 0
        assert r["fraction"] == pytest.approx(r["measure_s"] / (result["frequency"] / r["train_sps"]))
    assert (tmp_path / "cost.json").exists()


def test_report_plots_the_instruments(script_name, instrumented, tmp_path, capsys):
    path = Path(__file__).resolve().parent.parent / "scripts" / "report.py"
    spec = importlib.util.spec_from_file_location("report", path)
    report = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(report)
    out = tmp_path / "report"
    report.main([str(instrumented["measured"].parent), "--out", str(out)])
    bias_figure = {"aeq_td3": "fig6_bias_td3.png", "aeq_sac": "fig7_bias_sac.png"}[script_name]
    for name in (bias_figure, "fig4_familiarity.png", "fig4_counts_theory.png"):
        assert (out / name).stat().st_size > 0, name
    assert "warning" not in capsys.readouterr().err  # every row of bias.csv and familiarity.csv was read
    # the tracked counts beside theory/'s closed form for this buffer: within 5 sd, and theory's E[c] is right
    rows = [line.split(" | ") for line in (out / "familiarity_theory.md").read_text().splitlines()[2:]]
    assert rows
    for row in rows:
        measured, theory = float(row[5].split(" ± ")[0]), row[6].rstrip(" |").split(" ± ")
        assert abs(measured - float(theory[0])) <= 5 * float(theory[1]) + 1, row

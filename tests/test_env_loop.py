"""step_env: what the training loop stores at episode ends (termination versus truncation).

Shared by every script in SCRIPTS. The environment is a 1-D walk that terminates when the position reaches
GOAL and is truncated by gymnasium's TimeLimit after LIMIT steps; its observation is
[episode id, step in episode, position], so every stored transition tells which episode it came from.
"""
import gymnasium as gym
import numpy as np
import pytest

GOAL, LIMIT = 2.5, 4


class Walk(gym.Env):
    observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self):
        self.episode = -1

    def _obs(self):
        return np.array([self.episode, self.t, self.pos], dtype=np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.episode, self.t, self.pos = self.episode + 1, 0, 0.0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        self.pos += float(action[0])
        reward = 1.0 + self.pos
        return self._obs(), reward, self.pos >= GOAL, False, {}


def make_walk():
    # the wrappers make_env's environments carry (TimeLimit comes with gym.make of a registered env)
    return gym.wrappers.RecordEpisodeStatistics(gym.wrappers.TimeLimit(Walk(), max_episode_steps=LIMIT))


# per episode: the actions, and how it ends
EPISODES = [
    ([1.0, 1.0, 1.0], "terminated"),            # reaches 3.0 >= GOAL at step 3
    ([-1.0, -1.0, -1.0, -1.0], "truncated"),    # the time limit at step 4, far from the goal
    ([0.5, 0.5, 0.5, 1.0], "terminated"),        # reaches GOAL exactly at step 4, when the limit also hits
    ([1.0, -1.0, 1.0, 0.0], "truncated"),
    ([1.0, 1.0, 0.5], "terminated"),
]


def run_loop(algo):
    env = make_walk()
    rb = algo.ReplayBuffer(100, 3, 1, "cpu")
    obs, _ = env.reset(seed=0)
    returned, infos = [], []
    for actions, _ in EPISODES:
        for a in actions:
            obs, info = algo.step_env(env, obs, np.array([a], dtype=np.float32), rb)
            returned.append(np.asarray(obs).copy())
            infos.append(info)
    n = len(rb)
    stored = {name: getattr(rb, name)[:n].numpy() for name in ("obs", "actions", "rewards", "next_obs", "dones")}
    return stored, returned, infos


def expected_transitions():
    rows = []
    for e, (actions, end) in enumerate(EPISODES):
        pos = 0.0
        for t, a in enumerate(actions):
            new = pos + a
            last = t == len(actions) - 1
            rows.append(dict(obs=[e, t, pos], next_obs=[e, t + 1, new], reward=1.0 + new,
                             done=1.0 if last and end == "terminated" else 0.0, last=last, episode=e))
            pos = new
    return rows


def test_stored_transitions_match_hand_computed(algo):
    stored, _, _ = run_loop(algo)
    rows = expected_transitions()
    assert len(stored["obs"]) == len(rows)
    for k, row in enumerate(rows):
        np.testing.assert_array_equal(stored["obs"][k], row["obs"])
        np.testing.assert_array_equal(stored["next_obs"][k], row["next_obs"])
        assert stored["rewards"][k] == pytest.approx(row["reward"])
        assert stored["dones"][k] == row["done"], f"transition {k}"


def test_truncation_stores_done_zero_and_true_last_obs(algo):
    stored, _, _ = run_loop(algo)
    rows = expected_transitions()
    truncated = [k for k, r in enumerate(rows) if r["last"] and EPISODES[r["episode"]][1] == "truncated"]
    assert truncated
    for k in truncated:
        e = rows[k]["episode"]
        assert stored["dones"][k] == 0.0  # bootstrap through the time limit
        assert stored["next_obs"][k][0] == e and stored["next_obs"][k][1] == LIMIT  # not the reset obs


def test_termination_stores_done_one(algo):
    stored, _, _ = run_loop(algo)
    rows = expected_transitions()
    terminal = [k for k, r in enumerate(rows) if r["last"] and EPISODES[r["episode"]][1] == "terminated"]
    assert len(terminal) == 3  # including episode 2, terminated on the step the time limit hits
    for k in terminal:
        assert stored["dones"][k] == 1.0
    assert stored["dones"].sum() == len(terminal)  # no other transition is terminal


def test_no_transition_crosses_an_episode_boundary(algo):
    stored, _, _ = run_loop(algo)
    np.testing.assert_array_equal(stored["obs"][:, 0], stored["next_obs"][:, 0])
    np.testing.assert_array_equal(stored["next_obs"][:, 1], stored["obs"][:, 1] + 1)


def test_returns_reset_obs_and_episode_info_at_episode_end(algo):
    _, returned, infos = run_loop(algo)
    rows = expected_transitions()
    for k, row in enumerate(rows):
        if row["last"]:
            e = row["episode"]
            np.testing.assert_array_equal(returned[k], [e + 1, 0, 0.0])  # act next on the new episode's obs
            actions = EPISODES[e][0]
            assert infos[k] is not None
            assert int(np.asarray(infos[k]["l"])) == len(actions)
            expected_return = sum(1.0 + p for p in np.cumsum(actions))
            assert float(np.asarray(infos[k]["r"])) == pytest.approx(expected_return)
        else:
            np.testing.assert_array_equal(returned[k], row["next_obs"])
            assert infos[k] is None

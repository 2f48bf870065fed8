"""Learning checks (slow): AEQ-TD3 and TD3 get close to solving two small tasks within a fixed budget.

Run with `python -m pytest -m slow`; the budgets and the scores measured with them are in the README.
"""
import pytest

import aeq_td3

# (env, steps, learning_starts, eval_frequency, threshold on the final score): Pendulum-v1 counts as solved
# near -150 (a random policy scores about -1200), InvertedPendulum-v5 at its maximum, 1000.
TASKS = [
    ("Pendulum-v1", 12_000, 1_000, 500, -400.0),
    ("InvertedPendulum-v5", 40_000, 1_000, 1_000, 900.0),
]
VARIANTS = {"aeq-td3": {"num_q": 10, "q_target": "aeq"}, "td3": {"num_q": 2, "q_target": "min"}}


@pytest.mark.slow
@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("env_id,steps,learning_starts,eval_frequency,threshold", TASKS)
def test_gets_close_to_solved(tmp_path, monkeypatch, variant, env_id, steps, learning_starts, eval_frequency,
                              threshold):
    monkeypatch.chdir(tmp_path)
    args = aeq_td3.Args(env_id=env_id, total_timesteps=steps, learning_starts=learning_starts,
                        eval_frequency=eval_frequency, eval_episodes=5, seed=1, exp_name=variant,
                        **VARIANTS[variant])
    aeq_td3.check_args(args)
    # the final score is the mean of the last 10 evaluations, as in the paper's tables
    assert aeq_td3.train(args) >= threshold

"""Learning checks (slow): AEQ-TD3, TD3, AEQ-SAC and SAC get close to solving small tasks within a fixed budget.

Run with `python -m pytest -m slow`; the budgets and the scores measured with them are in docs/testing.md.
"""
import pytest

import aeq_sac
import aeq_td3

# (module, env, steps, learning_starts, eval_frequency, threshold on the final score, variant flags):
# Pendulum-v1 counts as solved near -150 (a random policy scores about -1200), InvertedPendulum-v5 at its
# maximum, 1000. AEQ-SAC runs with UTD 2 instead of the paper's 20 so that the check fits in minutes on 2 cores.
AEQ_TD3, TD3 = {"num_q": 10, "q_target": "aeq"}, {"num_q": 2, "q_target": "min"}
AEQ_SAC, SAC = {"num_q": 10, "q_target": "aeq", "utd_ratio": 2}, {"num_q": 2, "q_target": "min", "utd_ratio": 1}
# The order is the one `-m slow` hands them out in (tests/conftest.py): an xdist worker holds its next test while
# it runs one, so the longest check (AEQ-TD3 on InvertedPendulum, about 30 minutes on 2 cores) goes first and the
# shortest third, the one held behind it; the other worker starts on the second longest and takes the rest.
CHECKS = {
    "aeq-td3-invertedpendulum": (aeq_td3, "InvertedPendulum-v5", 50_000, 1_000, 1_000, 900.0, AEQ_TD3),
    "td3-invertedpendulum": (aeq_td3, "InvertedPendulum-v5", 50_000, 1_000, 1_000, 900.0, TD3),
    "sac-pendulum": (aeq_sac, "Pendulum-v1", 8_000, 1_000, 500, -400.0, SAC),
    "td3-pendulum": (aeq_td3, "Pendulum-v1", 12_000, 1_000, 500, -400.0, TD3),
    "aeq-td3-pendulum": (aeq_td3, "Pendulum-v1", 12_000, 1_000, 500, -400.0, AEQ_TD3),
    "aeq-sac-pendulum": (aeq_sac, "Pendulum-v1", 8_000, 1_000, 500, -400.0, AEQ_SAC),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", CHECKS)
def test_gets_close_to_solved(tmp_path, monkeypatch, name):
    algo, env_id, steps, learning_starts, eval_frequency, threshold, variant = CHECKS[name]
    monkeypatch.chdir(tmp_path)
    args = algo.Args(env_id=env_id, total_timesteps=steps, learning_starts=learning_starts,
                     eval_frequency=eval_frequency, eval_episodes=5, seed=1, exp_name=name, **variant)
    algo.check_args(args)
    # the final score is the mean of the last 10 evaluations, as in the paper's tables
    score = algo.train(args)
    print(f"{name}: {score:.1f}")
    assert score >= threshold

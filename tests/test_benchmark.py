import json
import os
import sys

import numpy as np
import pytest
import torch

import aeq_td3
import aeq_sac
from aeq_utils import kernels
import prestarted
from conftest import DEADLINE_S, EPS32, subprocess_env
from benchmarks.speed import (LoopAEQSAC, LoopAEQTD3, compare_sac_updates, compare_updates, copy_loop_to_ensemble,
                              loop_target, sac_learning_step, scripts_at)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(autouse=True)
def one_thread():
    # these small updates are quickest on one thread, especially on a busy 2-core machine
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.mark.parametrize("num_q,q_target", [(2, "aeq"), (10, "aeq"), (3, "nf"), (4, "min"), (5, "mean"),
                                            (5, "rf"), (6, "redq")])
def test_loop_matches_ensemble(num_q, q_target):
    # targets, losses, and every parameter after one update_critics / update_actor / update_targets, in float64;
    # the loop baseline computes its target on its own (loop_target), so agreement checks the scripts'
    # ensemble_target. compare_updates raises beyond float64's rounding (benchmarks/speed.py's `tolerances`)
    diffs = compare_updates(num_q=num_q, q_target=q_target, batch_size=64)
    assert {"losses/qf_loss", "actor_loss", "qf", "qf_target", "actor", "actor_target"} <= diffs.keys()


@pytest.mark.parametrize("num_q,q_target", [(10, "aeq"), (3, "redq"), (4, "rf")])
def test_sac_loop_matches_ensemble(num_q, q_target):
    # 3 G-updates then one more of each: statistics, log alpha, and every parameter of both agents, in float64
    # (compare_sac_updates raises beyond its rounding)
    diffs = compare_sac_updates(num_q=num_q, q_target=q_target, batch_size=64)
    assert {"losses/qf_loss", "losses/actor_loss", "losses/alpha_loss", "log_alpha", "qf", "qf_target",
            "actor"} <= diffs.keys()


@pytest.mark.parametrize("script,compare", [(aeq_td3, compare_updates), (aeq_sac, compare_sac_updates)])
def test_float64_agreement_check_sees_a_change_of_one_in_a_billion(script, compare, monkeypatch):
    # the derived tolerance is tight: a target off by a relative 1e-9, far below float32's precision, fails
    real = script.ensemble_target
    monkeypatch.setattr(script, "ensemble_target", lambda *a, **k: real(*a, **k) * (1 + 1e-9))
    with pytest.raises(AssertionError, match="disagree"):
        compare(num_q=10, q_target="aeq", batch_size=64)


def test_sac_check_detects_a_difference():
    args = aeq_sac.Args(num_q=2)
    low, high = -np.ones(2, dtype=np.float32), np.ones(2, dtype=np.float32)
    loop = LoopAEQSAC(args, 4, 2, low, high, "cpu")
    ens = aeq_sac.AEQSAC(args, 4, 2, low, high, "cpu")
    obs, act = torch.randn(8, 4), torch.rand(8, 2) * 2 - 1
    assert not torch.allclose(ens.qf(obs, act), torch.stack([c(obs, act) for c in loop.critics], 1))
    copy_loop_to_ensemble(loop, ens)
    torch.testing.assert_close(ens.qf(obs, act), torch.stack([c(obs, act) for c in loop.critics], 1))
    torch.testing.assert_close(ens.actor.get_action(obs)[2], loop.actor.get_action(obs)[2])


def test_sac_g_loop_never_reads_a_tensor_back_to_the_host(monkeypatch):
    # issue 9: on a GPU any read-back inside the G updates would stall each of them; alpha stays a device tensor
    args = aeq_sac.Args(num_q=3, utd_ratio=2, policy_frequency=2)
    low, high = -np.ones(2, dtype=np.float32), np.ones(2, dtype=np.float32)
    agent = aeq_sac.AEQSAC(args, 4, 2, low, high, "cpu")
    rb = aeq_sac.ReplayBuffer(64, 4, 2)
    for _ in range(64):
        rb.add(np.random.randn(4), np.random.uniform(-1, 1, 2), 1.0, np.random.randn(4), False)

    def read_back(self, *a, **k):
        raise AssertionError("a tensor was read back to the host inside the G-loop")

    for name in ("item", "tolist", "numpy", "__bool__", "__float__", "__int__"):
        monkeypatch.setattr(torch.Tensor, name, read_back)
    sac_learning_step(agent, rb, 16, args.utd_ratio, args.policy_frequency)
    monkeypatch.undo()
    assert agent.log_alpha.item() != 0.0  # alpha was updated


def test_same_interface():
    args = aeq_td3.Args(num_q=3)
    low, high = -np.ones(2, dtype=np.float32), np.ones(2, dtype=np.float32)
    loop = LoopAEQTD3(args, 4, 2, low, high, "cpu")
    ens = aeq_td3.AEQTD3(args, 4, 2, low, high, "cpu")
    rb = aeq_td3.ReplayBuffer(64, 4, 2)
    for _ in range(64):
        rb.add(np.random.randn(4), np.random.uniform(-1, 1, 2), 1.0, np.random.randn(4), False)
    data = rb.sample(16)
    assert loop.update_critics(data).keys() == ens.update_critics(data).keys()
    assert loop.update_actor(data).shape == ens.update_actor(data).shape == ()


def test_check_detects_a_difference():
    # the comparison is not vacuous: with different critic weights the Q values (and losses) differ
    args = aeq_td3.Args(num_q=2)
    low, high = -np.ones(2, dtype=np.float32), np.ones(2, dtype=np.float32)
    loop = LoopAEQTD3(args, 4, 2, low, high, "cpu")
    ens = aeq_td3.AEQTD3(args, 4, 2, low, high, "cpu")
    obs, act = torch.randn(8, 4), torch.rand(8, 2) * 2 - 1
    assert not torch.allclose(ens.qf(obs, act), torch.stack([c(obs, act) for c in loop.critics], 1))
    copy_loop_to_ensemble(loop, ens)
    torch.testing.assert_close(ens.qf(obs, act), torch.stack([c(obs, act) for c in loop.critics], 1))


def test_loop_target_by_hand():
    """The baseline's own target against numbers worked out by hand: q = (1, 2, 6) has mean 3, N - 1 std
    sqrt((4 + 1 + 9) / 2) = sqrt(7) and min 1."""
    q_list = [torch.tensor([1.0]), torch.tensor([2.0]), torch.tensor([6.0])]
    f = torch.tensor([0.5])
    root7 = np.sqrt(7.0)
    expected = {"mean": 3.0, "min": 1.0, "nf": 3.0 - 0.4 * root7, "aeq": 3.0 - (0.4 + 0.2 * 0.5) * root7}
    for mode, value in expected.items():
        # a handful of float32 operations on values of order 3: 16 roundings bound them
        assert loop_target(q_list, f, mode, 0.4, 0.2).item() == pytest.approx(value, rel=16 * EPS32), mode
    assert loop_target(q_list, f, "redq", 0.4, 0.2, num_min=3).item() == 1.0
    torch.manual_seed(0)
    rf = loop_target(q_list, f, "rf", 0.4, 0.2).item()
    assert 3.0 - 0.6 * root7 - 16 * EPS32 * 3.0 <= rf < 3.0 - 0.4 * root7


def test_against_runs_the_old_revision_on_its_own_aeq_utils():
    """--against REV times the scripts of REV with the kernels of REV: were they the working tree's, an
    old-against-new comparison of a kernel change would compare the new kernel with itself."""
    old = scripts_at("HEAD")
    for script in old.values():
        old_kernels = sys.modules[script.ensemble_mlp.__module__]
        assert old_kernels is not kernels and old_kernels.__file__ != kernels.__file__
    low, high = -np.ones(2, dtype=np.float32), np.ones(2, dtype=np.float32)
    agent = old["aeq_td3"].AEQTD3(old["aeq_td3"].Args(num_q=3), 4, 2, low, high, "cpu")
    rb = old["aeq_td3"].ReplayBuffer(64, 4, 2)
    for _ in range(64):
        rb.add(np.random.randn(4), np.random.uniform(-1, 1, 2), 1.0, np.random.randn(4), False)
    assert torch.isfinite(agent.update_critics(rb.sample(16))["losses/qf_loss"])


def test_speed_smoke(tmp_path):
    """benchmarks/speed.py runs end to end and writes every table; its agreement checks ran for each
    configuration and found the loop baselines and the ensembles equal. No timing is asserted: one round of
    3 steps measures nothing, timings belong in the benchmark's output."""
    out = tmp_path / "speed.json"
    cmd = [os.path.join(ROOT, "benchmarks", "speed.py"), "--steps", "3", "--rounds", "1",
           "--prefill", "300", "--buffer-size", "1000", "--sample-calls", "5", "--sample-rounds", "1",
           "--threads", "1", "--device", "cpu", "--sac-utd", "2", "--sac-steps", "1", "--json", str(out)]
    res = prestarted.run(cmd, ROOT, subprocess_env(), DEADLINE_S)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "check: LoopAEQTD3 and AEQTD3 agree" in res.stdout and "check: LoopAEQSAC and AEQSAC agree" in res.stdout
    assert "| N | ensemble SPS | loop SPS | ensemble / loop |" in res.stdout
    assert "| 2 |" in res.stdout and "| 10 |" in res.stdout
    assert "| N | G | ensemble env steps/s | loop env steps/s | ensemble / loop |" in res.stdout
    for name in ("TD3 N=2", "TD3 N=10", "SAC N=10 G=2"):  # a roofline row per configuration
        assert f"| {name} |" in res.stdout
    assert "ReplayBuffer.sample(256)" in res.stdout
    data = json.loads(out.read_text())
    assert [(c["agent"], c["num_q"], c["q_target"]) for c in data["checks"]] == [
        ("td3", 2, "min"), ("td3", 10, "aeq"), ("sac", 10, "aeq")]
    for check in data["checks"]:
        expected = {"losses/qf_loss", "qf", "qf_target", "actor"}
        expected |= {"actor_loss", "actor_target"} if check["agent"] == "td3" else {"losses/alpha_loss", "log_alpha"}
        assert expected <= check["diffs"].keys(), check
    assert [(row["num_q"], row["q_target"]) for row in data["sps"]] == [(2, "min"), (10, "aeq")]
    assert [(row["num_q"], row["utd_ratio"]) for row in data["sac"]] == [(10, 2)]
    for row in data["sps"] + data["sac"]:  # one timed round each, and the matmul count of a step
        assert len(row["ensemble_all"]) == len(row["loop_all"]) == len(row["bmm_peak_all"]) == 1
        assert row["matmul_gflop_per_step"] > 0
    assert [row["method"] for row in data["sample"]] == [
        "ReplayBuffer.sample(256)", "sample with max over all stored counts, O(size)"]
    assert all(sorted(map(int, row["us"])) == [10_000, 100_000, 1_000_000] for row in data["sample"])


def test_critic_ops_smoke(capsys):
    """benchmarks/critic_ops.py runs end to end: a row per operation and rewrite, and the matmuls inside TD3 steps
    adding up to no more than the steps. No timing or bit-equality is asserted: both belong to the machine."""
    from benchmarks import critic_ops
    critic_ops.main(["--num-q", "2", "--batch-size", "8", "--step-matmuls", "2", "--clock", "cpu"])
    out = capsys.readouterr().out
    for what, _, _ in critic_ops.CASES:
        assert f"| {what} |" in out
    shares = [float(line.rsplit("|", 2)[-2].strip().rstrip("%")) for line in out.splitlines()
              if line.startswith("| bmm |") or line.startswith("| baddbmm |")]
    assert shares and 0 < sum(shares) <= 100

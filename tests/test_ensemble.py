"""CriticEnsemble (shared by every script) and AEQ-TD3's updates (TD3 only, further down)."""
import copy
import itertools
import math

import numpy as np
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

from aeq_utils import kernels

from conftest import F64_TOL, capture_step_grads, float64_agent, fused_and_readable, perturb, random_batch

OBS_DIM, ACT_DIM, N = 5, 2, 4


def inputs(batch=16, seed=0, obs_dim=OBS_DIM, act_dim=ACT_DIM):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch, obs_dim, generator=g), torch.rand(batch, act_dim, generator=g) * 2 - 1


def reference_critics(ens):
    """One nn.Linear stack per critic, holding copies of the ensemble's weights (stored as [N, in, out])."""
    refs = []
    for i in range(len(ens.weights[0])):
        layers = []
        for w, b in zip(ens.weights, ens.biases):
            lin = nn.Linear(w.shape[1], w.shape[2], dtype=w.dtype)
            with torch.no_grad():
                lin.weight.copy_(w[i].T)
                lin.bias.copy_(b[i].reshape(-1))
            layers += [lin, nn.ReLU()]
        refs.append(nn.Sequential(*layers[:-1]))
    return refs


# ------------------------------------------------------------------------------------ shared: CriticEnsemble

def test_output_shape_and_matches_per_critic_reference(algo):
    torch.manual_seed(0)
    ens = algo.CriticEnsemble(N, OBS_DIM, ACT_DIM).double()
    obs, act = (t.double() for t in inputs())
    out = ens(obs, act)
    assert out.shape == (16, N)
    x = torch.cat([obs, act], dim=-1)
    for i, ref in enumerate(reference_critics(ens)):
        torch.testing.assert_close(out[:, i], ref(x).squeeze(-1), rtol=F64_TOL, atol=F64_TOL)


def test_gradients_match_per_critic_reference(algo):
    # the hand-written backward against autograd through N separate nn.Linear stacks: every weight and bias,
    # and the observations and actions (the actor's update differentiates through the actions)
    torch.manual_seed(0)
    ens = algo.CriticEnsemble(N, OBS_DIM, ACT_DIM).double()
    obs, act = (t.double() for t in inputs())
    g = torch.Generator().manual_seed(1)
    upstream = torch.randn(16, N, generator=g, dtype=torch.float64)  # a different weight per row and critic
    obs_e, act_e = obs.clone().requires_grad_(), act.clone().requires_grad_()
    (ens(obs_e, act_e) * upstream).sum().backward()
    refs = reference_critics(ens)
    obs_r, act_r = obs.clone().requires_grad_(), act.clone().requires_grad_()
    x = torch.cat([obs_r, act_r], dim=-1)
    sum((ref(x).squeeze(-1) * upstream[:, i]).sum() for i, ref in enumerate(refs)).backward()
    for k, (w, b) in enumerate(zip(ens.weights, ens.biases)):
        for i, ref in enumerate(refs):
            lin = ref[2 * k]
            torch.testing.assert_close(w.grad[i], lin.weight.grad.T, rtol=F64_TOL, atol=F64_TOL)
            torch.testing.assert_close(b.grad[i].reshape(-1), lin.bias.grad, rtol=F64_TOL, atol=F64_TOL)
    torch.testing.assert_close(obs_e.grad, obs_r.grad, rtol=F64_TOL, atol=F64_TOL)
    torch.testing.assert_close(act_e.grad, act_r.grad, rtol=F64_TOL, atol=F64_TOL)


def test_fused_kernel_passes_gradcheck(td3):
    # aeq_utils.kernels' hand-written backward against finite differences in float64 on a small ensemble, for
    # every input, and for the inputs alone (the actor's update, critics frozen) and the parameters alone (the
    # critics' update)
    torch.manual_seed(0)
    ens = td3.CriticEnsemble(3, 4, 2, hidden_sizes=(5, 5)).double()
    obs = torch.randn(6, 4, dtype=torch.float64)
    act = torch.rand(6, 2, dtype=torch.float64) * 2 - 1
    params = [*ens.weights, *ens.biases]

    def f(obs, act, *ps):
        w, b = ps[:3], ps[3:]
        return kernels.EnsembleMLP.apply(obs, act, w[0], b[0], w[1], b[1], w[2], b[2])

    for wanted in ("all", "inputs", "params"):
        tensors = [obs.clone(), act.clone(), *[p.detach().clone() for p in params]]
        for j, t in enumerate(tensors):
            t.requires_grad_(wanted == "all" or (wanted == "inputs") == (j < 2))
        assert torch.autograd.gradcheck(f, tensors)


@pytest.mark.parametrize("hidden_sizes", [(256, 256), (7, 5), (6,), (5, 4, 3)])
def test_readable_forward_is_what_the_fused_kernel_computes(algo, hidden_sizes):
    """The stock critic runs through aeq_utils.kernels; CriticEnsemble.layers is its readable definition. If this
    fails after an edit of `layers`, set FUSED_CRITIC = False in the script (the kernel only knows the stock net)."""
    assert algo.FUSED_CRITIC  # the default path is the fast one
    torch.manual_seed(0)
    ens = algo.CriticEnsemble(4, 6, 3, hidden_sizes=hidden_sizes).double()
    assert ens.fused == (len(hidden_sizes) == 2)  # the kernel only where it applies
    (q, grads), fused = fused_and_readable(ens)
    assert q.shape == (9, 4) and (fused is None) == (len(hidden_sizes) != 2)
    if fused is not None:
        q_fused, grads_fused = fused
        torch.testing.assert_close(q_fused, q, rtol=F64_TOL, atol=F64_TOL)
        for g_fused, g in zip(grads_fused, grads):
            torch.testing.assert_close(g_fused, g, rtol=F64_TOL, atol=F64_TOL)


def layer_normed(self, x):
    """CriticEnsemble.layers as a student edits it: a LayerNorm after each hidden layer's ReLU."""
    h = x
    for k, (w, b) in enumerate(zip(self.weights, self.biases)):
        h = torch.matmul(h, w) + b
        if k < len(self.weights) - 1:
            h = F.layer_norm(F.relu(h), h.shape[-1:])
    return h


@pytest.mark.parametrize("hidden_sizes", [(256, 256), (128, 128), (7, 5)])
def test_the_run_start_check_finds_the_stock_layers_and_the_kernel_alike(algo, hidden_sizes):
    ens = algo.CriticEnsemble(10, 11, 3, hidden_sizes=hidden_sizes)
    before = copy.deepcopy(ens.state_dict())
    state = torch.get_rng_state()
    assert kernels.fused_matches_layers(ens)
    assert torch.equal(torch.get_rng_state(), state)  # no global draw: a stock run's numbers stay as they were
    assert all(torch.equal(v, before[k]) for k, v in ens.state_dict().items())
    assert all(p.grad is None for p in ens.parameters())


def test_the_run_start_check_finds_an_edited_layers_and_turns_the_kernel_off_in_one_line(algo, monkeypatch,
                                                                                       capsys):
    monkeypatch.setattr(algo.CriticEnsemble, "layers", layer_normed)
    qf, qf_target = algo.CriticEnsemble(10, 11, 3), algo.CriticEnsemble(10, 11, 3)
    assert qf.fused and not kernels.fused_matches_layers(qf)
    kernels.use_fused_where_it_matches(algo.SCRIPT, qf, qf_target)
    assert not qf.fused and not qf_target.fused
    assert capsys.readouterr().err == (
        f"warning: CriticEnsemble.layers in {algo.SCRIPT}.py no longer computes what the fused kernel does (it "
        "knows only the stock two-layer ReLU net), so this run trains layers as written, through autograd (slower "
        "on a CPU); set FUSED_CRITIC = False there to say so\n")


def test_a_run_with_an_edited_layers_and_the_kernel_left_on_trains_layers_as_written(algo, script_name, tmp_path,
                                                                                     monkeypatch):
    """The student's edit with FUSED_CRITIC left on trains what FUSED_CRITIC = False trains, to the byte."""
    from conftest import run_main, tiny_args_for

    monkeypatch.setattr(algo.CriticEnsemble, "layers", layer_normed)
    runs = {}
    for fused in (True, False):
        monkeypatch.setattr(algo, "FUSED_CRITIC", fused)
        (tmp_path / str(fused)).mkdir()
        proc = run_main(algo, tiny_args_for(script_name, "--run-name", "r"), tmp_path / str(fused))
        assert proc.returncode == 0, proc.stderr
        runs[fused] = proc, (tmp_path / str(fused) / "runs" / "r" / "evaluations.csv").read_bytes()
    assert runs[True][1] == runs[False][1]
    assert [line for line in runs[True][0].stderr.splitlines() if "FUSED_CRITIC" in line] == [
        line for line in runs[True][0].stderr.splitlines() if line.startswith("warning: CriticEnsemble.layers")]
    assert "FUSED_CRITIC" in runs[True][0].stderr and "FUSED_CRITIC" not in runs[False][0].stderr


def test_critics_are_independent_at_init(algo):
    torch.manual_seed(0)
    ens = algo.CriticEnsemble(N, OBS_DIM, ACT_DIM)
    out = ens(*inputs()).detach()
    params = list(ens.parameters())
    assert params and all(p.shape[0] == N for p in params)
    for i in range(N):
        for j in range(i + 1, N):
            assert not torch.allclose(out[:, i], out[:, j])
            for p in params:
                assert not torch.equal(p[i], p[j])


def test_init_range_matches_nn_linear(algo):
    torch.manual_seed(0)
    ens = algo.CriticEnsemble(N, OBS_DIM, ACT_DIM).requires_grad_(False)
    for w, b in zip(ens.weights, ens.biases):
        bound = 1 / math.sqrt(w.shape[1])  # nn.Linear: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weight and bias
        for i in range(N):
            assert w[i].abs().max() <= bound and b[i].abs().max() <= bound
            # the full range is used (not a narrower init), and it is centred
            assert w[i].abs().max() > 0.9 * bound
            assert abs(float(w[i].mean())) < 0.1 * bound
    # the same distribution as nn.Linear: compare the spread of the hidden layer with a fresh nn.Linear's
    hidden = ens.weights[1]
    lin = nn.Linear(hidden.shape[1], hidden.shape[2])
    assert float(hidden.std()) == pytest.approx(float(lin.weight.detach().std()), rel=0.05)


def test_critic_i_loss_has_no_gradient_on_other_critics(algo):
    torch.manual_seed(0)
    ens = algo.CriticEnsemble(N, OBS_DIM, ACT_DIM)
    obs, act = inputs()
    i = 2
    ens(obs, act)[:, i].pow(2).mean().backward()
    for p in ens.parameters():
        for j in range(N):
            if j == i:
                assert p.grad[j].abs().sum() > 0
            else:
                assert torch.count_nonzero(p.grad[j]) == 0


# ------------------------------------------------------------------------------------ TD3 only: AEQTD3

LOW, HIGH = np.array([-2.0, 0.0], dtype=np.float32), np.array([2.0, 1.0], dtype=np.float32)


def make_agent(td3, **overrides):
    kw = dict(num_q=N, learning_rate=1e-3, gamma=0.9, tau=0.25, policy_noise=0.0, beta_b=0.3, beta_s=0.6)
    kw.update(overrides)
    torch.manual_seed(0)
    # float64, so that the hand computations below can be held to float64's rounding on any CPU
    return float64_agent(td3.AEQTD3(td3.Args(**kw), OBS_DIM, ACT_DIM, LOW, HIGH, "cpu"))


def make_batch(td3, batch=32, seed=0, dones=None):
    return random_batch(td3, OBS_DIM, ACT_DIM, LOW, HIGH, batch, seed, dones, dtype=torch.float64)


def hand_y(agent, data, mode):
    """rewards + gamma (1 - done) * target over the target nets, without smoothing noise (policy_noise = 0)."""
    args = agent.args
    with torch.no_grad():
        low, high = torch.as_tensor(LOW), torch.as_tensor(HIGH)
        next_actions = torch.max(torch.min(agent.actor_target(data.next_obs), high), low)
        q = agent.qf_target(data.next_obs, next_actions).double().numpy()
    mean, std = q.mean(axis=1), q.std(axis=1, ddof=1)
    f = data.familiarity.double().numpy()
    value = {"mean": mean, "min": q.min(axis=1), "nf": mean - args.beta_b * std,
             "aeq": mean - (args.beta_b + args.beta_s * f) * std}[mode]
    return torch.as_tensor(data.rewards.double().numpy() + args.gamma * (1 - data.dones.double().numpy()) * value)


def hand_critic_grads(agent_qf, data, y):
    qf = copy.deepcopy(agent_qf)
    qf.zero_grad(set_to_none=True)
    q = qf(data.obs, data.actions).double()
    ((q - y[:, None]) ** 2).mean(dim=0).sum().backward()  # each critic's MSE against the same y
    return [p.grad.detach().clone() for p in qf.parameters()]


def assert_proportional(actual, expected):
    """actual == c * expected for one c > 0 over all tensors (a sum or a mean over critics both pass)."""
    a = torch.cat([t.reshape(-1).double() for t in actual])
    e = torch.cat([t.reshape(-1).double() for t in expected])
    c = float(a @ e / (e @ e))
    assert c > 0
    torch.testing.assert_close(a, c * e, rtol=F64_TOL, atol=F64_TOL * float(a.abs().max()))


@pytest.mark.parametrize("mode", ["mean", "min", "nf", "aeq"])
def test_update_critics_regresses_all_critics_to_the_same_y(td3, mode):
    agent = make_agent(td3, q_target=mode)
    perturb(agent.qf)  # online critics differ from their targets
    perturb(agent.actor_target, seed=2)
    data = make_batch(td3)
    y = hand_y(agent, data, mode)
    before = [p.detach().clone() for p in agent.qf.parameters()]
    expected = hand_critic_grads(agent.qf, data, y)
    grads = capture_step_grads(agent.q_optimizer, list(agent.qf.parameters()))
    agent.update_critics(data)
    assert len(grads) == 1
    assert_proportional(grads[0], expected)
    # and the step was taken
    assert any(not torch.equal(b, p) for b, p in zip(before, agent.qf.parameters()))


def test_done_rows_do_not_bootstrap(td3):
    agent = make_agent(td3, q_target="aeq")
    data = make_batch(td3, dones=torch.ones(32))
    y = data.rewards.double()
    expected = hand_critic_grads(agent.qf, data, y)
    grads = capture_step_grads(agent.q_optimizer, list(agent.qf.parameters()))
    snapshot = copy.deepcopy(agent.qf.state_dict())
    agent.update_critics(data)
    # the same update with wildly different target nets: terminal rows ignore them
    agent.qf.load_state_dict(snapshot)
    agent.q_optimizer = torch.optim.Adam(agent.qf.parameters(), lr=agent.args.learning_rate)
    perturb(agent.qf_target, seed=5, scale=10.0)
    perturb(agent.actor_target, seed=6, scale=10.0)
    grads2 = capture_step_grads(agent.q_optimizer, list(agent.qf.parameters()))
    agent.update_critics(data)
    assert_proportional(grads[0], expected)
    for g1, g2 in zip(grads[0], grads2[0]):
        torch.testing.assert_close(g1, g2, rtol=F64_TOL, atol=F64_TOL * float(g1.abs().max()))


def target_actions_of_one_update(agent, data):
    """The actions a' at which update_critics evaluates the target critics."""
    seen, forward = [], agent.qf_target.forward

    def recording_forward(obs, actions):
        seen.append(actions.detach().clone())
        return forward(obs, actions)

    agent.qf_target.forward = recording_forward
    agent.update_critics(data)
    assert len(seen) == 1
    return seen[0]


def test_target_policy_smoothing_is_clipped_and_scaled(td3):
    noise_clip = 0.2
    agent = make_agent(td3, q_target="mean", policy_noise=0.5, noise_clip=noise_clip)
    data = make_batch(td3, batch=512)
    next_actions = target_actions_of_one_update(agent, data)
    low, high = torch.as_tensor(LOW), torch.as_tensor(HIGH)
    with torch.no_grad():
        pi = agent.actor_target(data.next_obs)
    scale = (high - low) / 2
    dev = next_actions - pi
    assert torch.all(next_actions >= low) and torch.all(next_actions <= high)
    # the noise is clipped to noise_clip, in units of the action scale
    assert torch.all(dev.abs() <= noise_clip * scale * (1 + F64_TOL))
    # noise is present in every dimension, and with policy_noise 0.5 > noise_clip the clip is reached
    unclamped = (next_actions > low + 1e-6) & (next_actions < high - 1e-6)
    for d in range(ACT_DIM):
        rel = dev[unclamped[:, d], d].abs() / scale[d]
        assert (rel > 1e-4).float().mean() > 0.95
        assert float(rel.max()) == pytest.approx(noise_clip, rel=F64_TOL)
        assert float((rel >= noise_clip * (1 - F64_TOL)).float().mean()) > 0.5  # on the clip


def test_update_targets_is_tau_lerp_of_all_parameters(td3):
    agent = make_agent(td3, tau=0.25)
    perturb(agent.qf, seed=3)
    perturb(agent.actor, seed=4)
    pairs = [(agent.qf, agent.qf_target), (agent.actor, agent.actor_target)]
    old = [([p.detach().clone() for p in net.parameters()], [p.detach().clone() for p in tgt.parameters()])
           for net, tgt in pairs]
    assert any(not torch.equal(a, b) for a, b in zip(*old[0]))
    agent.update_targets()
    for (net, tgt), (online0, target0) in zip(pairs, old):
        for p, t, p0, t0 in zip(net.parameters(), tgt.parameters(), online0, target0):
            torch.testing.assert_close(t.detach(), 0.75 * t0 + 0.25 * p0, rtol=F64_TOL, atol=F64_TOL)
            assert torch.equal(p.detach(), p0)  # online nets untouched
    for b_net, b_tgt in zip(agent.actor.buffers(), agent.actor_target.buffers()):
        assert torch.equal(b_net, b_tgt)  # action scale and bias stay the same


def test_actor_loss_is_mean_over_all_critics(td3):
    agent = make_agent(td3)
    perturb(agent.qf, seed=7, scale=0.3)  # critics disagree, so critic 0 alone or a min would differ
    data = make_batch(td3)
    actor_ref = copy.deepcopy(agent.actor)
    qf_ref = copy.deepcopy(agent.qf)
    q = qf_ref(data.obs, actor_ref(data.obs))  # [B, N]
    expected_loss = -(q.sum(dim=1) / N).mean()  # Eq. 14: the mean of all N critics, averaged over the batch
    expected_loss.backward()
    critic_params = [p.detach().clone() for p in agent.qf.parameters()]
    agent.q_optimizer.zero_grad(set_to_none=True)
    grads = capture_step_grads(agent.actor_optimizer, list(agent.actor.parameters()))
    loss = agent.update_actor(data)
    assert float(loss) == pytest.approx(expected_loss.item(), rel=F64_TOL)
    for g, p in zip(grads[0], actor_ref.parameters()):
        torch.testing.assert_close(g, p.grad, rtol=F64_TOL, atol=F64_TOL * float(p.grad.abs().max()))
    # the critics are neither changed nor given gradients, and stay trainable for the next critic update
    for p, p0 in zip(agent.qf.parameters(), critic_params):
        assert torch.equal(p.detach(), p0)
        assert p.grad is None
        assert p.requires_grad
    before = [p.detach().clone() for p in agent.qf.parameters()]
    agent.update_critics(data)
    assert all(not torch.equal(b, p) for b, p in zip(before, agent.qf.parameters()))


def test_one_adam_step_on_critic_i_leaves_other_critics_unchanged(td3):
    agent = make_agent(td3)
    obs, act = (t.double() for t in inputs(32, seed=3))
    before = [p.detach().clone() for p in agent.qf.parameters()]
    i = 1
    agent.q_optimizer.zero_grad(set_to_none=True)
    agent.qf(obs, act)[:, i].pow(2).mean().backward()
    agent.q_optimizer.step()
    for p, p0 in zip(agent.qf.parameters(), before):
        for j in range(N):
            if j == i:
                assert not torch.equal(p[j], p0[j])
            else:
                assert torch.equal(p[j].detach(), p0[j])


def test_target_actions_are_clamped_to_both_bounds(td3):
    """TD3's a' = clip(pi'(s') + noise, low, high): with a saturated target actor (pi'(s') on the bounds) about
    half of the noisy actions leave the box on either side, and each must be put back on the bound it crossed."""
    agent = make_agent(td3, q_target="mean", policy_noise=0.5, noise_clip=0.5)
    low, high = torch.as_tensor(LOW), torch.as_tensor(HIGH)

    class SaturatedActor(nn.Module):  # pi'(s') on the lower or upper bound, by the sign of s'
        def __init__(self):
            super().__init__()
            self.register_buffer("action_scale", (high - low) / 2)

        def forward(self, obs):
            return torch.where(obs[:, :ACT_DIM] > 0, high, low)

    agent.actor_target = SaturatedActor()
    data = make_batch(td3, batch=256)
    next_actions = target_actions_of_one_update(agent, data)
    assert torch.all(next_actions >= low) and torch.all(next_actions <= high)
    for d in range(ACT_DIM):  # clamped rows land exactly on the bound
        assert (next_actions[:, d] == low[d]).sum() > 10 and (next_actions[:, d] == high[d]).sum() > 10


def hand_next_q(agent, data):
    """The target critics at a' = clip(pi'(s')) (policy_noise = 0), float64, [B, N]."""
    with torch.no_grad():
        low, high = torch.as_tensor(LOW), torch.as_tensor(HIGH)
        next_actions = torch.max(torch.min(agent.actor_target(data.next_obs), high), low)
        return agent.qf_target(data.next_obs, next_actions).double()


@pytest.mark.parametrize("num_q, mode", [(1, "mean"), (2, "min"), (4, "aeq")])
def test_update_critics_statistics(td3, num_q, mode):
    """The statistics update_critics returns (logged at every update; aeq/penalty is Fig. 5's penalty term),
    against hand computations on the batch: the loss is each critic's own MSE to y, summed over the critics;
    qf_values the mean online Q; ensemble_mean_q the mean of Qbar (Eq. 6); uncertainty the mean N - 1 std
    (Eq. 7; 0 for one critic); familiarity the batch's mean F; penalty the mean of Qbar minus the target."""
    agent = make_agent(td3, q_target=mode, num_q=num_q)
    perturb(agent.qf)
    perturb(agent.actor_target, seed=2)
    data = make_batch(td3)
    next_q = hand_next_q(agent, data)
    with torch.no_grad():
        q = agent.qf(data.obs, data.actions).double()
    mean = next_q.mean(dim=1)
    std = next_q.std(dim=1) if num_q > 1 else torch.zeros_like(mean)
    f = data.familiarity.double()
    target = {"mean": mean, "min": next_q.min(dim=1).values,
              "aeq": mean - (agent.args.beta_b + agent.args.beta_s * f) * std}[mode]
    y = data.rewards.double() + agent.args.gamma * (1 - data.dones.double()) * target
    expected = {
        "losses/qf_loss": ((q - y[:, None]) ** 2).mean(dim=0).sum(),
        "losses/qf_values": q.mean(),
        "aeq/ensemble_mean_q": mean.mean(),
        "aeq/uncertainty": std.mean(),
        "aeq/familiarity": f.mean(),
        "aeq/penalty": (mean - target).mean(),
    }
    stats = agent.update_critics(data)
    assert stats.keys() == expected.keys()
    for key, value in expected.items():
        assert float(stats[key]) == pytest.approx(float(value), rel=F64_TOL, abs=F64_TOL), key


def is_proportional(actual, expected):
    a = torch.cat([t.reshape(-1).double() for t in actual])
    e = torch.cat([t.reshape(-1).double() for t in expected])
    c = float(a @ e / (e @ e))
    return c > 0 and torch.allclose(a, c * e, rtol=F64_TOL, atol=F64_TOL * float(a.abs().max()))


def test_update_critics_redq_takes_the_min_over_num_min_critics(td3):
    """REDQ's target in update_critics: the min over one random subset of --num-min critics, the same for every
    row. Of all 31 non-empty subsets of the 5 target critics, the critics' gradient matches the hand y of exactly
    one, and it has num_min = 3 members (not REDQ's default 2, not all 5)."""
    n, m = 5, 3
    agent = make_agent(td3, q_target="redq", num_q=n, num_min=m)
    perturb(agent.qf)
    data = make_batch(td3)
    # target critics whose minimum falls on each critic in some rows, so that different subsets give different y
    next_q = torch.randn(len(data.rewards), n, generator=torch.Generator().manual_seed(4))
    agent.qf_target.forward = lambda obs, actions: next_q
    bootstrap = agent.args.gamma * (1 - data.dones.double())
    expected = {s: hand_critic_grads(agent.qf, data, data.rewards.double() + bootstrap * next_q[:, list(s)].min(dim=1).values.double())
                for k in range(1, n + 1) for s in itertools.combinations(range(n), k)}
    grads = capture_step_grads(agent.q_optimizer, list(agent.qf.parameters()))
    agent.update_critics(data)
    matches = [s for s, e in expected.items() if is_proportional(grads[0], e)]
    assert len(matches) == 1 and len(matches[0]) == m, matches

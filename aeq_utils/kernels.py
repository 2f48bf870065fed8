"""The stock critic ensemble's forward and backward pass, written out by hand for speed on a CPU.

`ensemble_mlp` computes exactly what the scripts' readable `CriticEnsemble` forward computes for two hidden
ReLU layers, relu(x W1 + b1) -> relu(. W2 + b2) -> . W3 + b3 for N critics at once, but its backward is autograd's
chain rule written out with fewer passes over the [N, B, hidden] activations, which take half the step's time on
a CPU (benchmarks/speed.py): bias and ReLU in one in-place pass, ReLU's backward overwriting its gradient, the
last layer's input gradient a broadcast product instead of a K = 1 matmul, and no gradient for `obs` or the
weights unless asked for. Its gradients equal autograd's up to float rounding (tests/test_ensemble.py).
`use_fused_where_it_matches` checks that at a run's start, so that an edited `layers` trains as written.
"""
import copy

import torch

from aeq_utils.console import warn

# a comparison in float64 of quantities that meet fewer than 10,000 roundings each (a 3-layer MLP and its backward
# on 9 rows): any real difference (another activation, a normalisation) is many orders above this
MATCH_TOL = 10_000 * torch.finfo(torch.float64).eps


def relu_backward_(grad, out):
    """ReLU's backward in place: zero `grad` where the ReLU's output `out` is 0 (autograd's rule, no new tensor)."""
    return torch.ops.aten.threshold_backward(grad, out, 0, grad_input=grad)


def add_relu_(z, bias):
    """relu(z + bias), in place in z: one pass on a CPU (aten's fused _add_relu_ has only a CPU kernel)."""
    if z.device.type == "cpu":
        return torch.ops.aten._add_relu_(z, bias)
    return z.add_(bias).relu_()


class EnsembleMLP(torch.autograd.Function):
    """[B, obs_dim], [B, act_dim] and the stacked weights [N, in, out] and biases [N, 1, out] -> [N, B, 1]."""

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
        if need[6]:  # h2^T grad_q as the transpose of grad_q^T h2: the same bits, MKL's one-column bmm is 10x slower
            grads[6] = torch.bmm(grad_q.transpose(1, 2), h2).view_as(w3)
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


def ensemble_mlp(obs, actions, weights, biases):
    """The N critics' Q(s, a) as [B, N], from the stacked parameters of exactly three layers."""
    (w1, w2, w3), (b1, b2, b3) = weights, biases
    return EnsembleMLP.apply(obs, actions, w1, b1, w2, b2, w3, b3).squeeze(-1).T  # [N, B, 1] -> [B, N]


def fused_matches_layers(critic):
    """Whether ensemble_mlp computes what `critic.layers` does: Q and the gradients of a weighted sum of it (inputs
    and every parameter) on 9 seeded rows, in float64 on a copy of the critic (the critic, its gradients and the
    global random state are left as they were), each within MATCH_TOL of its size."""
    twin = copy.deepcopy(critic).to(torch.float64)
    device, in_dim, num_q = twin.weights[0].device, twin.weights[0].shape[1], twin.weights[0].shape[0]
    g = torch.Generator().manual_seed(0)
    x = torch.randn(9, in_dim, generator=g, dtype=torch.float64).to(device)
    upstream = torch.randn(9, num_q, generator=g, dtype=torch.float64).to(device)

    def q_and_grads(fused):
        twin.fused = fused
        obs, actions = (part.clone().requires_grad_(True) for part in x.split([in_dim // 2, in_dim - in_dim // 2], 1))
        q = twin(obs, actions)
        if q.shape != upstream.shape:  # an edit that changed what forward returns
            return q.detach(), ()
        grads = torch.autograd.grad((q * upstream).sum(), [obs, actions, *twin.parameters()], allow_unused=True)
        return q.detach(), grads

    def same(a, b):  # None: a parameter that one path does not use
        if a is None or b is None:
            return a is b
        return a.shape == b.shape and torch.allclose(a, b, rtol=MATCH_TOL, atol=MATCH_TOL * float(b.abs().max()))

    (q_fused, fused_grads), (q, grads) = q_and_grads(True), q_and_grads(False)
    return same(q_fused, q) and len(fused_grads) == len(grads) and all(map(same, fused_grads, grads))


def use_fused_where_it_matches(script, *critics):
    """Leaves the fused kernel on for `critics` (one architecture: an ensemble and its target) where it computes
    what their readable `layers` does; otherwise turns it off, so that the run trains `layers` as written, and says
    so in one line. Costs milliseconds at a run's start and changes no number of a stock run."""
    if critics[0].fused and not fused_matches_layers(critics[0]):
        warn(f"CriticEnsemble.layers in {script}.py no longer computes what the fused kernel does (it knows only the "
             "stock two-layer ReLU net), so this run trains layers as written, through autograd (slower on a CPU); "
             "set FUSED_CRITIC = False there to say so")
        for critic in critics:
            critic.fused = False

"""The stock critic ensemble's forward and backward pass, written out by hand for speed on a CPU.

`ensemble_mlp` computes exactly what the scripts' readable `CriticEnsemble` forward computes for two hidden
ReLU layers, relu(x W1 + b1) -> relu(. W2 + b2) -> . W3 + b3 for N critics at once, but its backward is autograd's
chain rule written out with fewer passes over the [N, B, hidden] activations, which take half the step's time on
a CPU (benchmarks/speed.py): bias and ReLU in one in-place pass, ReLU's backward overwriting its gradient, the
last layer's input gradient a broadcast product instead of a K = 1 matmul, and no gradient for `obs` or the
weights unless asked for. Its gradients equal autograd's up to float rounding (tests/test_ensemble.py).
"""
import torch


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

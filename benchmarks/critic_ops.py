"""The critic step's operations one by one, at the stock shapes, each beside the alternatives tried for it: its
time per call and whether the alternative gives the same bits (the same-seed fingerprints, tests/fingerprints.py,
hold only if it does, on this machine's kernels).

    python benchmarks/critic_ops.py             # about a minute on one core
    python benchmarks/critic_ops.py --clock cpu  # this process's CPU time, steadier beside other jobs
    python benchmarks/critic_ops.py --step-matmuls 60  # also each matmul's time inside 60 AEQ-TD3 steps

Shapes: N critics, a batch of B rows, hidden width 256, HalfCheetah's 17 + 6 inputs. "Same bits" is checked at
batch sizes 1-40, 64, 100, 128, 255, 256, 257 and 1000 (random values of each size), so that a rewrite whose bits
agree only for some sizes (the vector width's multiples) counts as not the same.
"""
import argparse
import collections
import os
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # run as a script too
from aeq_utils.kernels import add_relu_, relu_backward_  # noqa: E402

HIDDEN, IN_DIM = 256, 23
CHECK_SIZES = (*range(1, 41), 64, 100, 128, 255, 256, 257, 1000)


def tensors(n, b, seed):
    g = torch.Generator().manual_seed(seed)
    t = {"x": torch.randn(b, IN_DIM, generator=g), "w1": torch.randn(n, IN_DIM, HIDDEN, generator=g) / 5,
         "b1": torch.randn(n, 1, HIDDEN, generator=g), "w2": torch.randn(n, HIDDEN, HIDDEN, generator=g) / 16,
         "b2": torch.randn(n, 1, HIDDEN, generator=g), "w3": torch.randn(n, HIDDEN, 1, generator=g) / 16,
         "b3": torch.randn(n, 1, 1, generator=g), "grad_q": torch.randn(n, b, 1, generator=g),
         "grad": torch.randn(n, b, HIDDEN, generator=g)}
    t["h1"] = add_relu_(torch.bmm(t["x"].expand(n, -1, -1), t["w1"]), t["b1"])
    t["h2"] = add_relu_(torch.bmm(t["h1"], t["w2"]), t["b2"])
    return t


def chunked_forward(t, chunk):
    """The target critics' forward chunk by chunk of critics, each chunk's activations small enough for L2."""
    n, out = t["w1"].shape[0], []
    for s in range(0, n, chunk):
        c = slice(s, s + chunk)
        h1 = add_relu_(torch.bmm(t["x"].expand(len(t["w1"][c]), -1, -1), t["w1"][c]), t["b1"][c])
        h2 = add_relu_(torch.bmm(h1, t["w2"][c]), t["b2"][c])
        out.append(torch.baddbmm(t["b3"][c], h2, t["w3"][c]))
    return torch.cat(out)


# (what, the kernel's operation, an alternative with the same sum): each a function of the tensors
CASES = [
    ("last layer's weight gradient h2^T grad_q (kept: the kernel computes the transpose)",
     lambda t: torch.bmm(t["h2"].transpose(1, 2), t["grad_q"]),
     lambda t: torch.bmm(t["grad_q"].transpose(1, 2), t["h2"]).transpose(1, 2)),
    ("last layer h2 W3 + b3, as W3^T h2^T + b3 from a transposed copy of h2",
     lambda t: torch.baddbmm(t["b3"], t["h2"], t["w3"]),
     lambda t: torch.baddbmm(t["b3"].expand(-1, -1, t["h2"].shape[1]), t["w3"].transpose(1, 2),
                             t["h2"].transpose(1, 2).contiguous()).transpose(1, 2)),
    ("last layer h2 W3 + b3, one addmm per critic",
     lambda t: torch.baddbmm(t["b3"], t["h2"], t["w3"]),
     lambda t: torch.stack([torch.addmm(b, h, w) for b, h, w in zip(t["b3"], t["h2"], t["w3"])])),
    ("hidden layer h1 W2, as (W2^T h1^T)^T (the layout the transposed last layer reads)",
     lambda t: torch.bmm(t["h1"], t["w2"]),
     lambda t: torch.bmm(t["w2"].transpose(1, 2), t["h1"].transpose(1, 2)).transpose(1, 2)),
    ("first layer x W1, as one [B, in] x [in, N*256] matmul viewed as [N, B, 256]",
     lambda t: torch.bmm(t["x"].expand(len(t["w1"]), -1, -1), t["w1"]),
     lambda t: torch.mm(t["x"], t["w1"].permute(1, 0, 2).reshape(IN_DIM, -1)).view(
         len(t["x"]), len(t["w1"]), HIDDEN).transpose(0, 1)),
    ("first layer's weight gradient x^T grad, as (grad^T x)^T",
     lambda t: torch.bmm(t["x"].expand(len(t["w1"]), -1, -1).transpose(1, 2), t["grad"]),
     lambda t: torch.bmm(t["grad"].transpose(1, 2), t["x"].expand(len(t["w1"]), -1, -1)).transpose(1, 2)),
    ("target forward, whole, and in chunks of 2 critics",
     lambda t: chunked_forward(t, len(t["w1"])), lambda t: chunked_forward(t, 2)),
    ("target forward, whole, and critic by critic",
     lambda t: chunked_forward(t, len(t["w1"])), lambda t: chunked_forward(t, 1)),
]
# the passes between the matmuls, for scale
PASSES = [
    ("bias + ReLU, in place", lambda t: add_relu_(t["grad"], t["b2"])),
    ("ReLU's backward, in place", lambda t: relu_backward_(t["grad"], t["h2"])),
    ("bias gradient, a sum over the batch", lambda t: t["grad"].sum(dim=1, keepdim=True)),
    ("hidden layer h1 W2", lambda t: torch.bmm(t["h1"], t["w2"])),
]


def per_call_ms(fn, clock, calls=20, rounds=7):
    fn()
    times = []
    for _ in range(rounds):
        start = clock()
        for _ in range(calls):
            fn()
        times.append((clock() - start) / calls * 1e3)
    return statistics.median(times)


def step_matmuls(steps, num_q, clock):
    """The time of each batched matmul (torch.bmm, torch.baddbmm: all the critics' matmuls) inside `steps`
    learning-phase steps of AEQ-TD3 on HalfCheetah (benchmarks/speed.py's TD3Runner), by `clock`, grouped by shapes
    (T: a transposed operand), against the whole step."""
    from benchmarks.speed import TD3Runner
    runner = TD3Runner("ensemble", num_q, "aeq", torch.device("cpu"), seed=1, prefill=2000, buffer_size=100_000)
    runner.run(10)
    spent, originals = collections.defaultdict(lambda: [0, 0.0]), {name: getattr(torch, name) for name in ("bmm", "baddbmm")}

    def timed(name):
        def call(*tensors):
            start = clock()
            out = originals[name](*tensors)
            key = (name, ", ".join(str(list(t.shape)) + ("T" if t.dim() == 3 and t.stride(1) == 1 and t.shape[2] > 1
                                                         else "") for t in tensors))
            spent[key][0] += 1
            spent[key][1] += clock() - start
            return out
        return call

    try:
        for name in originals:
            setattr(torch, name, timed(name))
        start = clock()
        runner.run(steps)
        total = clock() - start
    finally:
        for name, fn in originals.items():
            setattr(torch, name, fn)
    print(f"\n{steps} AEQ-TD3 steps (N = {num_q}): {total / steps * 1e3:.1f} ms per step; its batched matmuls:\n")
    print("| operation | shapes | calls per step | ms per call | share of the step |\n|---|---|---|---|---|")
    for (name, shapes), (calls, seconds) in sorted(spent.items(), key=lambda kv: -kv[1][1]):
        print(f"| {name} | {shapes} | {calls / steps:.1f} | {seconds / calls * 1e3:.3f} | {100 * seconds / total:.1f}% |")
    print(f"| all | | | | {100 * sum(s for _, s in spent.values()) / total:.1f}% |")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--num-q", type=int, default=10)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--clock", choices=("wall", "cpu"), default="wall")
    p.add_argument("--step-matmuls", type=int, default=0, metavar="STEPS",
                   help="also time each batched matmul inside this many AEQ-TD3 steps (0: none)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    clock = time.process_time if args.clock == "cpu" else time.perf_counter
    t = tensors(args.num_q, args.batch_size, seed=0)
    print(f"N = {args.num_q}, B = {args.batch_size}, hidden {HIDDEN}, {args.threads} thread(s), torch "
          f"{torch.__version__}, {torch.backends.cpu.get_cpu_capability()}, median ms per call by the {args.clock} "
          f"clock\n")
    print("| operation | direct form (ms) | rewritten (ms) | same bits at every batch size checked |")
    print("|---|---|---|---|")
    for what, kernel_op, alternative in CASES:
        differ = [b for b in CHECK_SIZES
                  if not torch.equal(kernel_op(u := tensors(args.num_q, b, seed=b)), alternative(u))]
        same = "yes" if not differ else f"no (differ at B = {', '.join(map(str, differ[:6]))}{', ...' if len(differ) > 6 else ''})"
        print(f"| {what} | {per_call_ms(lambda: kernel_op(t), clock):.3f} | "
              f"{per_call_ms(lambda: alternative(t), clock):.3f} | {same} |")
    print("\n| pass over [N, B, 256] | ms |\n|---|---|")
    for what, fn in PASSES:
        print(f"| {what} | {per_call_ms(lambda: fn(t), clock):.3f} |")
    if args.step_matmuls:
        step_matmuls(args.step_matmuls, args.num_q, clock)


if __name__ == "__main__":
    main()

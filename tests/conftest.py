"""Shared fixtures for the AEQ tests.

SCRIPTS lists the single-file algorithms that share the ReplayBuffer, ensemble_target, CriticEnsemble,
check_args, step_env, evaluate and the command-line conventions: every shared check runs over each of them.
Checks that only hold for TD3 (target policy smoothing, AEQTD3's update methods) use the `td3` fixture
instead; SAC's own checks are in tests/test_sac.py.
"""
import contextlib
import importlib
import io
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import prestarted

# The runs in process too get one intra-op thread, as subprocess_env gives the subprocesses: on 2 shared cores a
# second thread spin-waits for a busy core, and a tiny run takes 10-30 times as long. It also makes a checkpoint
# written in a subprocess resume in process with the torch thread count it was made with.
torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parent.parent


def pytest_collection_modifyitems(items):
    """xdist groups (pytest.ini's --dist loadgroup): a test file's tests of one script (the `script_name`
    parameter), and its tests of none, each run on one worker, where the module fixtures they share are made
    once (those of one script are made per script anyway, so the two scripts' halves of a file may go to two
    workers). A slow test (a learning check, a sweep's real runs: minutes each, sharing no fixture) is a unit of
    its own, so that `-m slow` spreads them over the workers in collection order (test_learning.py's CHECKS says
    why its order matters)."""
    for item in items:
        if item.get_closest_marker("slow") is None:
            script = getattr(item, "callspec", None) and item.callspec.params.get("script_name")
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::")[0] + (f"::{script}" if script else "")))


SCRIPTS = ["aeq_td3", "aeq_sac"]
TD3_SCRIPT = "aeq_td3"

# A valid run that is as small as a Hopper run can be: 200 steps, learning from step 100, an evaluation of one
# episode every 100 steps (2 rows), on the CPU (the runs compare bitwise, which a GPU does not promise; CUDA has
# tests/test_cuda.py). Scripts in SCRIPTS accept all of these flags.
TINY_ARGS = [
    "--env-id", "Hopper-v5",
    "--total-timesteps", "200",
    "--learning-starts", "100",
    "--eval-frequency", "100",
    "--eval-episodes", "1",
    "--buffer-size", "1000",
    "--batch-size", "32",
    "--num-q", "3",
    "--no-cuda",
]


# What each script adds to TINY_ARGS in the tiny runs: SAC's default 20 critic updates a step would make them 10
# times slower; 2 updates with the policy every second one still run its whole update loop.
SCRIPT_TINY_ARGS = {"aeq_sac": ["--utd-ratio", "2", "--policy-frequency", "2"]}


def tiny_args_for(name, *extra):
    """TINY_ARGS with the script's own small settings, then `extra` (a later flag overrides an earlier one)."""
    return [*TINY_ARGS, *SCRIPT_TINY_ARGS.get(name, []), *map(str, extra)]


def run_main(algo, argv, cwd):
    """`python <script>.py argv` in cwd, run as algo.main() in this process (a subprocess costs a Python + torch
    start), from a fixture of any scope. Returns a CompletedProcess as the real process would end:
    sys.exit("message") is exit 1 with the message on stderr, as the interpreter does it; main() returning is
    exit 0. The working folder, sys.argv and the SIGTERM handler (main() installs its own) are restored."""
    out, err = io.StringIO(), io.StringIO()
    handler = signal.getsignal(signal.SIGTERM)
    code = 0
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        mp.chdir(cwd)
        mp.setattr(sys, "argv", [f"{algo.SCRIPT}.py", *map(str, argv)])
        try:
            algo.main()
        except SystemExit as e:
            code = e.code
            if isinstance(code, str):
                print(code, file=sys.stderr)
                code = 1
            elif code is None:
                code = 0
        finally:
            signal.signal(signal.SIGTERM, handler)
    return subprocess.CompletedProcess(argv, code, out.getvalue(), err.getvalue())


def main_in_process(algo, argv, cwd, monkeypatch, capsys):
    """run_main for a test: the working folder stays `cwd` for the rest of the test."""
    monkeypatch.chdir(cwd)
    capsys.readouterr()
    return run_main(algo, argv, cwd)


def script_path(name):
    return ROOT / f"{name}.py"


def subprocess_env():
    env = dict(os.environ)
    # the machine has 2 shared cores and several runs go in parallel: one intra-op thread per run is faster
    env["OMP_NUM_THREADS"] = "1"
    env["MKL_NUM_THREADS"] = "1"
    env["PYTHONUNBUFFERED"] = "1"
    env["CUDA_VISIBLE_DEVICES"] = ""  # every run on the CPU, whatever its flags (CUDA has tests/test_cuda.py)
    return env


# How long a test waits on a subprocess before calling it hung. The tests wait on state (a row written, a process
# ended), never on time, so a long deadline costs nothing when things work; this one holds with three suites
# side by side on 2 cores, where a tiny run's Python and torch start alone can take a minute.
DEADLINE_S = 900


def _run_script(name, args, cwd, timeout=DEADLINE_S):
    """Runs `python <name>.py args...` in `cwd` (a process forked from tests/prestarted.py's server, which has
    done the imports); returns the CompletedProcess (text stdout / stderr)."""
    return prestarted.run([script_path(name), *args], cwd, subprocess_env(), timeout)


def with_default_sigint():
    """For Popen's preexec_fn: Ctrl-C as in a terminal. A shell's background job (CI started with `&`) ignores
    SIGINT, the child would inherit that, and Python then never raises KeyboardInterrupt."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _popen_script(name, args, cwd):
    """`python <name>.py args...` in `cwd`, running: a Popen-like process (tests/prestarted.py), text pipes."""
    return prestarted.popen([script_path(name), *args], cwd, subprocess_env())


def _find_run_dir(cwd):
    """The one run directory a script wrote under cwd/runs."""
    runs = Path(cwd) / "runs"
    assert runs.is_dir(), f"no runs/ directory in {cwd}"
    dirs = [d for d in runs.iterdir() if d.is_dir()]
    assert len(dirs) == 1, f"expected one run directory under {runs}, found {dirs}"
    return dirs[0]


# Float tolerances (docs/testing.md#float-tolerances). Two correct computations of one number that round in
# another order (AVX2 against AVX-512 kernels, a batched matmul against a loop) differ by at most one eps per
# rounding, relative to the size of what was summed. So a comparison names how many roundings its quantity
# meets and the size it is relative to, never a constant one machine happened to meet; and where the code
# allows, the comparisons run in float64, where such a tolerance is tight enough to catch any real change.
EPS32 = torch.finfo(torch.float32).eps  # 1.2e-7
EPS64 = torch.finfo(torch.float64).eps  # 2.2e-16
ROUNDINGS = 10_000  # more than any compared number here meets: a 256-wide, 3-layer MLP and its backward, a batch
F64_TOL = ROUNDINGS * EPS64  # 2.2e-12 of a quantity's size
# a float32 critic's output computed in another order (a batch against one row): a 256-wide, 3-layer MLP rounds
# each output fewer than 1000 times
MLP_F32_TOL = 1000 * EPS32  # 1.2e-4


def float64_agent(agent):
    """The agent with its networks, optimizers' parameters and bounds in float64 (its code is dtype-generic)."""
    from benchmarks.speed import cast_agent
    return cast_agent(agent, torch.float64)


def random_batch(algo, obs_dim, act_dim, low, high, batch=32, seed=0, dones=None, dtype=torch.float32):
    """A Batch of the script's type with random fields (a third of the rows terminal, unless `dones` is given),
    its float fields in `dtype`."""
    batch = _random_batch(algo, obs_dim, act_dim, low, high, batch, seed, dones)
    return type(batch)(*(t.to(dtype) if t.is_floating_point() else t for t in batch))


def _random_batch(algo, obs_dim, act_dim, low, high, batch, seed, dones):
    g = torch.Generator().manual_seed(seed)
    obs, next_obs = torch.randn(batch, obs_dim, generator=g), torch.randn(batch, obs_dim, generator=g)
    low, high = torch.as_tensor(low), torch.as_tensor(high)
    actions = low + (high - low) * torch.rand(batch, act_dim, generator=g)
    rewards = torch.randn(batch, generator=g)
    if dones is None:
        dones = (torch.rand(batch, generator=g) < 0.3).float()
    familiarity = torch.rand(batch, generator=g)
    return algo.Batch(obs, actions, rewards, next_obs, dones, familiarity, torch.arange(batch))


def fused_and_readable(ens, device="cpu"):
    """The float64 ensemble's (3 action dimensions) Q on 9 seeded inputs and the gradients of a weighted sum of
    it (observations, actions, every parameter), through CriticEnsemble.layers and then through the fused kernel
    where it applies: ((q, grads) readable, (q, grads) fused or None)."""
    g = torch.Generator().manual_seed(0)
    obs_dim = ens.weights[0].shape[1] - 3
    obs = torch.randn(9, obs_dim, generator=g, dtype=torch.float64).to(device)
    act = (torch.rand(9, 3, generator=g, dtype=torch.float64) * 2 - 1).to(device)
    upstream = torch.linspace(-1, 1, 9 * ens.weights[0].shape[0], dtype=torch.float64, device=device).reshape(9, -1)

    def q_and_grads(fused):
        ens.fused = fused
        ens.zero_grad()
        o, a = obs.clone().requires_grad_(True), act.clone().requires_grad_(True)
        q = ens(o, a)
        (q * upstream).sum().backward()
        return q.detach(), [o.grad, a.grad, *[p.grad.clone() for p in ens.parameters()]]

    can_fuse = ens.fused
    return q_and_grads(False), q_and_grads(True) if can_fuse else None


def perturb(module, seed=1, scale=0.1):
    """Adds seeded Gaussian noise to every parameter (so that online and target nets differ)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(torch.randn(p.shape, generator=g) * scale)


def capture_step_grads(optimizer, params):
    """Wraps optimizer.step to record the gradients it is about to apply."""
    grads, step = [], optimizer.step

    def wrapped(*a, **k):
        grads.append([None if p.grad is None else p.grad.detach().clone() for p in params])
        return step(*a, **k)

    optimizer.step = wrapped
    return grads


@pytest.fixture(scope="session", params=SCRIPTS)
def script_name(request):
    return request.param


@pytest.fixture(scope="session")
def algo(script_name):
    """The algorithm module (aeq_td3, later aeq_sac) for the checks that hold for every script."""
    return importlib.import_module(script_name)


@pytest.fixture(scope="session")
def td3():
    return importlib.import_module(TD3_SCRIPT)


@pytest.fixture(scope="session")
def run_script():
    return _run_script


@pytest.fixture(scope="session")
def popen_script():
    return _popen_script


@pytest.fixture(scope="session")
def find_run_dir():
    return _find_run_dir


@pytest.fixture(scope="session")
def tiny_args():
    return list(TINY_ARGS)


@pytest.fixture(scope="session")
def script_args(script_name):
    """The tiny run's flags for the script under test (TINY_ARGS with SAC's small UTD)."""
    return tiny_args_for(script_name)

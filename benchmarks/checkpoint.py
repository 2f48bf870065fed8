"""How long a checkpoint of a full replay buffer takes: 1e6 stored HalfCheetah-v5 transitions, N = 10 critics.

    python benchmarks/checkpoint.py                      # aeq_td3, 3 rounds, in a temporary folder under .
    python benchmarks/checkpoint.py --script aeq_sac --rounds 5 --dir /scratch/me

Each round times, with the script's own functions: gathering the training state (training_state, which copies
the buffer's filled rows), writing it (save_checkpoint: torch.save, fsync, rename, fsync of the folder), and
resuming from it (load_checkpoint and restore_training_state, which replays the training env's episode, here
999 steps into a 1000-step episode, the worst case). The buffer holds random rows: only its shape matters.
Write to the file system the runs will use (--dir): a network file system is slower than a local disk.
It also times one evaluation (--eval-episodes HalfCheetah episodes of 1000 steps), the longest a SIGTERM can
wait for the step in progress to end before its checkpoint: the grace before SIGKILL should cover both.
"""
import argparse
import importlib
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # run as a script too
from aeq_utils.checkpoint import (load_checkpoint, restore_training_state, save_checkpoint,  # noqa: E402
                                  training_state)
from aeq_utils.run_folder import RunFolder  # noqa: E402

ENV_ID, STORED, EPISODE_STEPS = "HalfCheetah-v5", 1_000_000, 999


def setup(algo, device):
    """The components of a run 1e6 steps in: a full buffer, an agent whose optimizers hold state, mid-episode envs."""
    args = algo.Args(env_id=ENV_ID, buffer_size=STORED, total_timesteps=STORED, checkpoint_frequency=STORED,
                     cuda=device.type == "cuda")
    env, eval_env = algo.make_env(ENV_ID, args.seed)(), algo.make_env(ENV_ID, args.seed + 100)()
    obs, _ = env.reset(seed=args.seed)
    eval_env.reset(seed=args.seed + 100)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    agent = algo.AEQTD3 if hasattr(algo, "AEQTD3") else algo.AEQSAC
    agent = agent(args, obs_dim, act_dim, env.action_space.low, env.action_space.high, device)
    rb = algo.ReplayBuffer(STORED, obs_dim, act_dim, device)
    rb.storage.normal_()
    rb.counts.random_(0, 500)
    rb.max_count.fill_(int(rb.counts.max()))
    rb.size, rb.ptr = STORED, 0
    data = rb.sample(args.batch_size)
    agent.update_critics(data)  # so that the critics' Adam holds its moments
    (agent.update_actor if hasattr(agent, "update_actor") else agent.update_actor_and_alpha)(data)
    for _ in range(EPISODE_STEPS):
        obs, _, _, _, _ = env.step(env.action_space.sample())
    loop = {"obs": torch.as_tensor(obs), "evaluations": [[5000 * (i + 1), 1.0, 0.5, 1000.0] for i in range(200)],
            "nonfinite": torch.zeros((), dtype=torch.bool, device=device), "latest": {}, "wall_time_s": 1.0}
    return args, {"agent": agent, "rb": rb, "env": env, "eval_env": eval_env}, loop


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--script", default="aeq_td3", choices=["aeq_td3", "aeq_sac"])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--dir", default=".", help="where to write the checkpoint (a temporary folder inside it)")
    parser.add_argument("--cuda", action="store_true", help="keep the buffer and the agent on the GPU")
    parser.add_argument("--eval-episodes", type=int, default=10, help="episodes of the timed evaluation")
    opts = parser.parse_args()
    algo = importlib.import_module(opts.script)
    device = torch.device("cuda" if opts.cuda else "cpu")
    args, components, loop = setup(algo, device)
    run_dir = tempfile.mkdtemp(prefix="checkpoint-benchmark-", dir=opts.dir)
    path = RunFolder(run_dir).checkpoint_file
    times = {"gather": [], "write": [], "resume": []}
    try:
        for _ in range(opts.rounds):
            t0 = time.perf_counter()
            state = training_state(algo.SCRIPT, STORED, args, components, loop, device)
            t1 = time.perf_counter()
            save_checkpoint(path, state)
            t2 = time.perf_counter()
            del state
            ckpt = load_checkpoint(RunFolder(run_dir), args, algo.SCRIPT)
            restore_training_state(ckpt, components, device)
            t3 = time.perf_counter()
            del ckpt
            for name, seconds in zip(times, (t1 - t0, t2 - t1, t3 - t2)):
                times[name].append(seconds)
        size = os.path.getsize(path)
    finally:
        shutil.rmtree(run_dir)
    t0 = time.perf_counter()
    algo.evaluate(components["agent"].actor, components["eval_env"], opts.eval_episodes, device)
    evaluation = time.perf_counter() - t0
    cpu = platform.processor() or platform.machine()
    print(f"{opts.script}, {ENV_ID} shapes, {STORED:.0e} stored transitions, N = {args.num_q}; device {device}; "
          f"{os.cpu_count()} CPUs ({cpu}), torch {torch.__version__}, {torch.get_num_threads()} threads; "
          f"written under {os.path.abspath(opts.dir)}")
    print(f"checkpoint file: {size / 1e6:.0f} MB")
    print("step                                            median (s)  all rounds (s)")
    labels = {"gather": "gather the state (training_state)", "write": "write it (save_checkpoint)",
              "resume": "resume (load_checkpoint + restore_training_state)"}
    for name, label in labels.items():
        print(f"{label:<48}{statistics.median(times[name]):>10.2f}  {', '.join(f'{t:.2f}' for t in times[name])}")
    total = [sum(ts) for ts in zip(times["gather"], times["write"])]
    print(f"{'checkpoint (gather + write)':<48}{statistics.median(total):>10.2f}")
    print(f"{f'one evaluation ({opts.eval_episodes} episodes)':<48}{evaluation:>10.2f}")


if __name__ == "__main__":
    main()

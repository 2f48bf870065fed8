"""The cost of one bias measurement (aeq_td3.BiasMeter) against the training between two measurements.

    python benchmarks/bias_cost.py      # the paper's size, M = 1000 states, horizon 1000: ~10 min on 2 cores
    python benchmarks/bias_cost.py --states 8 --horizon 10 --train-steps 5 --rounds 1   # smoke run

HalfCheetah-v5 never terminates, so every rollout runs the whole horizon: the most a measurement can cost.
One measurement and one chunk of AEQ-TD3 learning-phase steps (benchmarks/speed.py's Runner) alternate in
interleaved rounds; the fraction reported is the median measurement's seconds over the seconds that
--frequency training steps take at the median training rate.
"""
import argparse
import json
import os
import statistics
import sys
import tempfile
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # run as a script too
import aeq_td3  # noqa: E402
from benchmarks.speed import ENV_ID, Runner, interleaved, machine  # noqa: E402


def measured_buffer(num, seed):
    """`num` random-action HalfCheetah transitions with their simulator states, as --bias-eval-frequency stores."""
    env = aeq_td3.make_env(ENV_ID, seed)()
    rb = aeq_td3.ReplayBuffer(num, *env.observation_space.shape, *env.action_space.shape,
                              sim_state_dim=aeq_td3.sim_state_size(env))
    obs, _ = env.reset(seed=seed)
    for _ in range(num):
        obs, _ = aeq_td3.step_env(env, obs, env.action_space.sample(), rb)
    return rb


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--states", type=int, default=1000, help="M, the states of one measurement (the paper's 1000)")
    p.add_argument("--horizon", type=int, default=aeq_td3.BIAS_HORIZON, help="rollout steps per state")
    p.add_argument("--frequency", type=int, default=50_000, help="training steps between two measurements (the paper's)")
    p.add_argument("--train-steps", type=int, default=500, help="learning-phase steps timed per round")
    p.add_argument("--rounds", type=int, default=2, help="timed rounds (after one warm-up round of training only)")
    p.add_argument("--num-q", type=int, default=10)
    p.add_argument("--prefill", type=int, default=5000, help="random transitions stored before timing")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--threads", type=int, default=0, help="torch.set_num_threads (0: torch's own choice)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)

    runner = Runner("ensemble", args.num_q, device, args.seed, prefill=args.prefill, buffer_size=100_000)
    rb = measured_buffer(args.prefill, args.seed)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        meter = aeq_td3.BiasMeter(ENV_ID, args.states, 0.99, args.seed, f"{tmp}/bias.csv", horizon=args.horizon)
        setup_s = time.perf_counter() - start
        runner.run(args.train_steps)  # warm-up

        def measure():
            start = time.perf_counter()
            meter.measure(runner.agent.actor, runner.agent.qf, rb)
            if device.type == "cuda":
                torch.cuda.synchronize()
            return time.perf_counter() - start

        measure_s, sps = interleaved([measure, lambda: runner.run(args.train_steps)], args.rounds, warmup=0)
        meter.close()
    measure_s, sps = statistics.median(measure_s), statistics.median(sps)
    train_s = args.frequency / sps
    result = {"machine": machine(), "device": str(device), "env": ENV_ID, "states": args.states,
              "horizon": args.horizon, "num_q": args.num_q, "meter_setup_s": setup_s, "measure_s": measure_s,
              "measure_env_steps_per_s": args.states * args.horizon / measure_s, "train_sps": sps,
              "frequency": args.frequency, "train_s_between": train_s, "fraction": measure_s / train_s}
    print(f"{result['machine']}, device {device}")
    print(f"BiasMeter({ENV_ID}, M={args.states}, horizon {args.horizon}): made in {setup_s:.1f} s; one measurement "
          f"{measure_s:.1f} s ({result['measure_env_steps_per_s']:.0f} simulator steps/s)")
    print(f"AEQ-TD3 N={args.num_q} training: {sps:.1f} steps/s, so {args.frequency} steps take {train_s:.0f} s")
    print(f"measurement / training between two measurements: {result['fraction']:.3f} "
          f"(median of {args.rounds} interleaved rounds)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
    return result


if __name__ == "__main__":
    main()

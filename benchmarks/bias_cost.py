"""The cost of one bias measurement (aeq_utils.bias.RestoredStateBiasMeter, TD3's setting) against the training between two measurements.

    python benchmarks/bias_cost.py      # the paper's size, M = 1000 states, horizon 1000: ~10 min on 2 cores
    python benchmarks/bias_cost.py --states 8 --horizon 10 --train-steps 5 --rounds 1   # smoke run

HalfCheetah-v5 never terminates, so every rollout runs the whole horizon: the most a measurement can cost.
One measurement and one chunk of AEQ-TD3 learning-phase steps (benchmarks/speed.py's TD3Runner) alternate in
interleaved rounds; the fraction reported is the median measurement's seconds over the seconds that
--frequency training steps take at the median training rate, by the wall clock and by this process's CPU time.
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
from aeq_utils.bias import BIAS_HORIZON, RestoredStateBiasMeter  # noqa: E402
from aeq_utils.run_folder import BIAS  # noqa: E402
from aeq_utils.sim_state import sim_state_size  # noqa: E402
from benchmarks.speed import ENV_ID, TD3Runner, interleaved, machine  # noqa: E402


def measured_buffer(num, seed, device):
    """`num` random-action HalfCheetah transitions with their simulator states, as --bias-eval-frequency stores,
    on the agent's device as in training."""
    env = aeq_td3.make_env(ENV_ID, seed)()
    rb = aeq_td3.ReplayBuffer(num, *env.observation_space.shape, *env.action_space.shape, device,
                              sim_state_dim=sim_state_size(env))
    obs, _ = env.reset(seed=seed)
    for _ in range(num):
        obs, _ = aeq_td3.step_env(env, obs, env.action_space.sample(), rb)
    return rb


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--states", type=int, default=1000, help="M, the states of one measurement (the paper's 1000)")
    p.add_argument("--horizon", type=int, default=BIAS_HORIZON, help="rollout steps per state")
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

    runner = TD3Runner("ensemble", args.num_q, "aeq", device, args.seed, prefill=args.prefill, buffer_size=100_000)
    rb = measured_buffer(args.prefill, args.seed, device)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        meter = RestoredStateBiasMeter(ENV_ID, args.states, 0.99, args.seed, f"{tmp}/{BIAS}", horizon=args.horizon)
        setup_s = time.perf_counter() - start
        runner.run(args.train_steps)  # warm-up

        def timed(fn):
            """fn's wall-clock and CPU (this process) seconds: on a shared machine the wall clock also counts
            other jobs' time slices, the CPU time only this work."""
            wall, cpu = time.perf_counter(), time.process_time()
            fn()
            if device.type == "cuda":
                torch.cuda.synchronize()
            return time.perf_counter() - wall, time.process_time() - cpu

        measurement = lambda: timed(lambda: meter.measure(runner.agent, rb))  # noqa: E731
        training = lambda: timed(lambda: runner.run(args.train_steps))  # noqa: E731
        rounds = interleaved({"measurement": measurement, "training": training}, args.rounds, warmup=0)
        meter.close()
    result = {"machine": machine(), "device": str(device), "env": ENV_ID, "states": args.states,
              "horizon": args.horizon, "num_q": args.num_q, "frequency": args.frequency, "meter_setup_s": setup_s}
    for k, clock in enumerate(("wall", "cpu")):
        measure_s = statistics.median(m[k] for m in rounds["measurement"])
        train_s = statistics.median(t[k] for t in rounds["training"]) / args.train_steps * args.frequency
        result[clock] = {"measure_s": measure_s, "measure_env_steps_per_s": args.states * args.horizon / measure_s,
                         "train_sps": args.frequency / train_s, "train_s_between": train_s,
                         "fraction": measure_s / train_s}
    print(f"{result['machine']}, device {device}; BiasMeter({ENV_ID}, M={args.states}, horizon {args.horizon}) made "
          f"in {setup_s:.1f} s; AEQ-TD3 N={args.num_q}; median of {args.rounds} interleaved rounds")
    for clock in ("wall", "cpu"):
        r = result[clock]
        print(f"{clock:>4} clock: one measurement {r['measure_s']:.1f} s ({r['measure_env_steps_per_s']:.0f} simulator "
              f"steps/s); training {r['train_sps']:.1f} steps/s, so {args.frequency} steps take "
              f"{r['train_s_between']:.0f} s; measurement / training between two: {r['fraction']:.3f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
    return result


if __name__ == "__main__":
    main()

"""Same-seed fingerprints: the sha256 of evaluations.csv, bias.csv and familiarity.csv of short real runs.

A refactor that claims "no result changed" is checked against fingerprints recorded from the code before it
(tests/fingerprints.json, one set per CPU capability, torch version and MuJoCo version: float results differ
between AVX-512 and AVX2 kernels, and MuJoCo 4.1.0 moved Hopper's physics in the last bits). Each case is a
short Hopper run of one script and one --q-target, instruments on or off; the "resumed" cases stop at half the
budget with a checkpoint and continue with --resume to the full budget, and must match the uninterrupted run.

    python tests/fingerprints.py --record      # write this machine's fingerprints from the code as it is
    python tests/fingerprints.py               # compare with them (tests/test_fingerprints.py does this)
"""
import argparse
import contextlib
import hashlib
import importlib
import json
import os
import signal
import sys
import tempfile
from pathlib import Path

import mujoco
import torch

ROOT = Path(__file__).resolve().parent.parent
FILE = Path(__file__).with_name("fingerprints.json")
CSVS = ("evaluations.csv", "bias.csv", "familiarity.csv")
TOTAL = 600
BASE = ["--env-id", "Hopper-v5", "--total-timesteps", str(TOTAL), "--learning-starts", "100",
        "--eval-frequency", "100", "--eval-episodes", "1", "--buffer-size", "1000", "--batch-size", "32",
        "--num-q", "3"]
SCRIPT_ARGS = {"aeq_td3": [], "aeq_sac": ["--utd-ratio", "2", "--policy-frequency", "2"]}
INSTRUMENTS = ["--bias-eval-frequency", "200", "--bias-eval-states", "4", "--track-indices", "0", "50", "300",
               "--track-frequency", "100"]
MODES = ("aeq", "nf", "rf", "min", "mean", "redq")


def cases():
    """name -> (script, flags, resumed)."""
    out = {}
    for script in SCRIPT_ARGS:
        for mode in MODES:
            out[f"{script}/{mode}"] = (script, ["--q-target", mode], False)
        out[f"{script}/aeq+instruments"] = (script, ["--q-target", "aeq", *INSTRUMENTS], False)
        out[f"{script}/aeq+instruments+resumed"] = (script, ["--q-target", "aeq", *INSTRUMENTS], True)
    return out


def machine_key():
    return f"{torch.backends.cpu.get_cpu_capability()}/torch {torch.__version__}/mujoco {mujoco.__version__}"


def _main(module, argv):
    sys.argv = [f"{module.__name__}.py", *argv]
    handler = signal.getsignal(signal.SIGTERM)
    try:
        module.main()
    except SystemExit as e:
        if e.code not in (None, 0):
            raise RuntimeError(f"{module.__name__} {' '.join(argv)} exited with {e.code!r}") from None
    finally:
        signal.signal(signal.SIGTERM, handler)


def run_case(script, flags, resumed):
    """Runs one case in this process in a temporary folder; returns {csv name: sha256} of the files it wrote."""
    sys.path.insert(0, str(ROOT))
    module = importlib.import_module(script)
    argv = [*BASE, *SCRIPT_ARGS[script], *flags, "--seed", "3", "--run-name", "run"]
    threads, cwd = torch.get_num_threads(), os.getcwd()
    torch.set_num_threads(1)  # the same kernels on every machine of one CPU capability
    with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stdout(open(os.devnull, "w")):
        try:
            os.chdir(tmp)
            if resumed:
                half = [*argv, "--checkpoint-frequency", "100"]
                half[half.index("--total-timesteps") + 1] = str(TOTAL // 2)
                _main(module, half)
                _main(module, ["--resume", "runs/run", "--total-timesteps", str(TOTAL)])
            else:
                _main(module, argv)
            run_dir = Path(tmp, "runs", "run")
            return {name: hashlib.sha256((run_dir / name).read_bytes()).hexdigest()
                    for name in CSVS if (run_dir / name).exists()}
        finally:
            os.chdir(cwd)
            torch.set_num_threads(threads)


def recorded():
    """This machine's recorded fingerprints, or None where none were recorded for its CPU capability."""
    if not FILE.exists():
        return None
    return json.loads(FILE.read_text()).get(machine_key())


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--record", action="store_true", help="write this machine's fingerprints")
    parser.add_argument("--only", default="", help="compare only the cases whose name contains this")
    args = parser.parse_args()
    got = {name: run_case(*case) for name, case in cases().items() if args.only in name}
    if args.record:
        table = json.loads(FILE.read_text()) if FILE.exists() else {}
        if args.only:
            sys.exit("error: --record records every case (drop --only)")
        table[machine_key()] = got
        FILE.write_text(json.dumps(table, indent=1, sort_keys=True) + "\n")
        print(f"recorded {len(got)} cases for {machine_key()} in {FILE}")
        return
    want = recorded()
    if want is None:
        sys.exit(f"error: no fingerprints recorded for {machine_key()}: run with --record on the code to compare to")
    bad = [name for name in got if got[name] != want.get(name)]
    for name in bad:
        print(f"differs: {name}")
    print(f"{len(got) - len(bad)} of {len(got)} cases match the fingerprints of {machine_key()}")
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()

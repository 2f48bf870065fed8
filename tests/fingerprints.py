"""Same-seed fingerprints: the sha256 of evaluations.csv, bias.csv and familiarity.csv of short real runs.

A refactor that claims "no result changed" is checked against fingerprints recorded from the code before it
(tests/fingerprints.json, one set per machine kind, `machine_key()`: float results differ between AVX-512 and
AVX2 kernels, between CPU vendors (MKL picks its kernels by the hardware, whatever ATEN_CPU_CAPABILITY forces
on torch), and between MuJoCo releases (4.1.0 moved Hopper's physics in the last bits). Each case is a short
Hopper run on the CPU of one script and one --q-target, instruments on or off; the "resumed" cases stop at half
the budget with a checkpoint and continue with --resume to the full budget, and must match the uninterrupted run.

    python tests/fingerprints.py --record      # write this machine's fingerprints from the code as it is
    python tests/fingerprints.py               # compare all 16 cases with them (pytest -m fingerprints too)
"""
import argparse
import contextlib
import hashlib
import importlib
import json
import os
import platform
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
BASE = ["--no-cuda", "--env-id", "Hopper-v5", "--total-timesteps", str(TOTAL), "--learning-starts", "100",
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


# the cases the default suite runs (a minute less than all 16): the plain run of each script, and the instrumented
# one resumed, whose files are those recorded for the uninterrupted instrumented case as well
DEFAULT_CASES = tuple(f"{script}/{case}" for script in SCRIPT_ARGS for case in ("aeq", "aeq+instruments+resumed"))
RESUMED = "+resumed"  # a case's name with it: the uninterrupted case's name without it


def cpu_hardware():
    """The CPU's vendor and the widest vector ISA torch would pick on it unforced ("GenuineIntel AVX512")."""
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.machine() or "unknown"
    vendor = next((line.split(":")[1].strip() for line in info.splitlines() if line.startswith("vendor_id")), "")
    flags = set(next((line.split(":")[1].split() for line in info.splitlines() if line.startswith("flags")), []))
    isa = ("AVX512" if {"avx512f", "avx512bw", "avx512vl", "avx512dq"} <= flags
           else "AVX2" if {"avx2", "fma"} <= flags else "DEFAULT")
    return f"{vendor or platform.machine()} {isa}"


def machine_key():
    """What a set of fingerprints holds for: the device (always the CPU), torch's kernels as chosen (forced or
    not), the hardware they ran on, torch and MuJoCo. A forced AVX2 on an AVX-512 Xeon gets
    "cpu/AVX2 kernels on GenuineIntel AVX512/...", never a native AVX2 machine's key."""
    return (f"cpu/{torch.backends.cpu.get_cpu_capability()} kernels on {cpu_hardware()}/torch {torch.__version__}"
            f"/mujoco {mujoco.__version__}")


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
    with tempfile.TemporaryDirectory() as tmp, open(os.devnull, "w") as quiet, contextlib.redirect_stdout(quiet):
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
    """This machine's recorded fingerprints, or None where none were recorded for its kind (`machine_key`)."""
    if not FILE.exists():
        return None
    return json.loads(FILE.read_text()).get(machine_key())


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--record", action="store_true", help="write this machine's fingerprints")
    parser.add_argument("--only", default="", help="compare only the cases whose name contains this")
    args = parser.parse_args()
    if not args.record and recorded() is None:  # before minutes of runs
        sys.exit(f"error: no fingerprints recorded for {machine_key()}: run with --record on the code to compare to")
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
    bad = [name for name in got if got[name] != want.get(name)]
    for name in bad:
        print(f"differs: {name}")
    print(f"{len(got) - len(bad)} of {len(got)} cases match the fingerprints of {machine_key()}")
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()

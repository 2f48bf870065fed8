"""tests/prestarted.py, which starts the suite's script processes: a forked process must end, print and take
signals as a Python started for it would, or every test that runs a script through it checks the wrong thing."""
import os
import signal
import subprocess
import sys

import prestarted
from conftest import DEADLINE_S, ROOT, subprocess_env

# "sleeping" inside the try: a SIGINT right after it must find the handler
SLEEPER = ("import time\ntry:\n    print('sleeping', flush=True)\n    time.sleep(600)\nexcept KeyboardInterrupt:\n"
           "    print('interrupted', flush=True)\n    raise")


def both(code, tmp_path, *args):
    """The code run by the server and by a new Python, each in tmp_path: (forked, real) CompletedProcess."""
    forked = prestarted.run(["-c", code, *args], tmp_path, subprocess_env(), DEADLINE_S)
    real = subprocess.run([sys.executable, "-c", code, *args], cwd=tmp_path, env=subprocess_env(),
                          capture_output=True, text=True, timeout=DEADLINE_S)
    return forked, real


def test_a_test_processes_scripts_are_forked_in_every_phase_of_a_test():
    """PYTEST_CURRENT_TEST changes between a fixture and its test; the server must serve both."""
    proc = prestarted.popen(["-c", "pass"], ROOT, subprocess_env())
    proc.communicate(timeout=DEADLINE_S)
    assert isinstance(proc, prestarted.Forked) and proc.returncode == 0
    key = prestarted.import_key
    assert key({**subprocess_env(), "PYTEST_CURRENT_TEST": "other (setup)"}) == key(subprocess_env())
    assert key({**subprocess_env(), "OMP_NUM_THREADS": "2"}) != key(subprocess_env())


def test_argv_cwd_env_output_and_exit_codes_are_a_real_pythons(tmp_path):
    shown = ("import os, sys\nprint(sys.argv, os.getcwd(), os.environ['OMP_NUM_THREADS'], repr(sys.path[0]))\n"
             "print('to stderr', file=sys.stderr)\n")
    for end in ("sys.exit(3)", "sys.exit('a message')", "raise ValueError('broken')"):  # a str exit is 1, on stderr
        forked, real = both(shown + end, tmp_path, "an argument")
        assert (forked.returncode, forked.stdout) == (real.returncode, real.stdout)
        assert forked.stderr.splitlines()[-1] == real.stderr.splitlines()[-1]
        assert forked.stderr == real.stderr or end.startswith("raise")  # a traceback's frames differ


def test_signals_reach_the_script_as_in_a_real_python(tmp_path):
    for sig, code in ((signal.SIGINT, -signal.SIGINT), (signal.SIGTERM, -signal.SIGTERM),
                      (signal.SIGKILL, -signal.SIGKILL)):
        proc = prestarted.popen(["-c", SLEEPER], tmp_path, subprocess_env())
        assert proc.stdout.readline() == "sleeping\n"  # the tests signal a run once it has written something
        assert proc.pid != os.getpid() and proc.poll() is None
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=DEADLINE_S)
        assert proc.returncode == code, (sig, proc.returncode)
        assert ("interrupted" in out) == (sig == signal.SIGINT)


def test_a_script_of_the_repository_runs_as_main_with_its_own_folder_first_on_the_path(tmp_path):
    script = ROOT / "scripts" / "report.py"
    forked = prestarted.run([script, "--help"], tmp_path, subprocess_env(), DEADLINE_S)
    real = subprocess.run([sys.executable, script, "--help"], cwd=tmp_path, env=subprocess_env(),
                          capture_output=True, text=True, timeout=DEADLINE_S)
    assert (forked.returncode, forked.stdout) == (real.returncode, real.stdout) and "usage:" in real.stdout
    assert not prestarted.forkable([tmp_path / "copy.py"])  # a copy elsewhere would see this tree's modules

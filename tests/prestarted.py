"""The tests' script processes, forked from a Python that has already imported what the scripts import.

Most of a tiny run's process is its start: about 2.5 s of CPU on the 2-core machines here, for torch, gymnasium,
MuJoCo, and torch._dynamo that torch's optimizers import on their first use; the suite starts dozens of them. A
fork of a process that has done those imports starts in milliseconds and is still a real process: its own pid,
signals, exit status, stdout and stderr, and the interpreter's own way to end (SystemExit's message, a traceback,
atexit, a KeyboardInterrupt), because the forked child leaves the server's loop and runs the script at the top
level of this file, as `python script.py` would run it.

The server (`python tests/prestarted.py SOCKET`, started by `popen` once per test process and environment) takes
one connection per process: the test sends {argv, cwd, env} with its pipes' write ends (SCM_RIGHTS); a watcher
forked for it forks the script's process, sends its pid, then its exit status (negative for a signal, as Popen's
returncode). The server exits when the test process that started it closes its stdin (at exit, or when it dies).

Only what the server imported at its start is shared, so `popen` forks only this repository's own scripts and
`python -c` code, from a server started in the same environment (one per environment: an in-process sweep sets
PYTHONPATH for its jobs, say); a test that runs any other command starts a real subprocess, and so does a test
whose point is a fresh interpreter (which modules a start imports, a snippet that must set up its own sys.path).
"""
import json
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MESSAGE_BYTES = 1 << 20  # a request: argv, cwd and the environment


# --------------------------------------------------------------------------------------------------- the server

def serve(path):
    """Imports, then forks a script process per request. Returns only in a script process: (request, pipes)."""
    sys.path.insert(0, str(ROOT))
    import torch._dynamo  # noqa: F401  (torch.optim's first use imports it: 40% of a script's start)
    import aeq_sac  # noqa: F401
    import aeq_td3  # noqa: F401
    sys.path.remove(str(ROOT))
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    listener.bind(path)
    listener.listen(64)
    signal.signal(signal.SIGCHLD, signal.SIG_IGN)  # the kernel reaps the watchers
    print("ready", flush=True)
    while True:
        ready, _, _ = select.select([listener, sys.stdin], [], [])
        if sys.stdin in ready:  # the test process closed our stdin: it has ended
            sys.exit(0)
        conn, _ = listener.accept()
        message, fds, _, _ = socket.recv_fds(conn, MESSAGE_BYTES, 2)
        if os.fork() == 0:
            listener.close()
            signal.signal(signal.SIGCHLD, signal.SIG_DFL)
            pid = os.fork()
            if pid == 0:
                conn.close()
                return json.loads(message), fds
            for fd in fds:
                os.close(fd)  # the script's process holds the pipes: the test sees EOF when it ends
            try:
                conn.send(str(pid).encode())
                _, status = os.waitpid(pid, 0)
                conn.send(str(os.waitstatus_to_exitcode(status)).encode())
            except BrokenPipeError:  # the test stopped waiting for this process
                pass
            os._exit(0)
        conn.close()
        for fd in fds:
            os.close(fd)


def become(request, fds):
    """Turns the forked child into the process `python *argv` would be (cwd, environment, streams, signals,
    sys.argv and sys.path[0]); returns the code's text for `-c`, else None (run the script of sys.argv[0])."""
    stdin = os.open(os.devnull, os.O_RDONLY)
    for fd, to in ((stdin, 0), (fds[0], 1), (fds[1], 2)):
        os.dup2(fd, to)
        os.close(fd)
    os.chdir(request["cwd"])
    os.environ.clear()
    os.environ.update(request["env"])
    # a Python's start: Ctrl-C raises KeyboardInterrupt, SIGPIPE is ignored, every other signal at its default
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGPIPE, signal.SIG_IGN)
    argv = request["argv"]
    if argv[0] == "-c":
        sys.argv, sys.path[0] = ["-c", *argv[2:]], ""
        return argv[1]
    sys.argv, sys.path[0] = argv, str(Path(argv[0]).resolve().parent)
    return None


# ---------------------------------------------------------------------------------------------- the test's side

class Forked:
    """A process from the server, with the part of subprocess.Popen's interface the tests use (text pipes)."""

    def __init__(self, path, argv, cwd, env):
        out_read, out_write = os.pipe()
        err_read, err_write = os.pipe()
        self.args, self.returncode = argv, None
        self._conn = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self._conn.connect(path)
        request = json.dumps({"argv": [str(a) for a in argv], "cwd": str(cwd), "env": env}).encode()
        socket.send_fds(self._conn, [request], [out_write, err_write])
        os.close(out_write)
        os.close(err_write)
        self.pid = int(self._conn.recv(64))
        self.stdout, self.stderr = open(out_read), open(err_read)

    def poll(self):
        if self.returncode is None:
            ready, _, _ = select.select([self._conn], [], [], 0)
            if ready:
                self.returncode = int(self._conn.recv(64))
        return self.returncode

    def wait(self, timeout=None):
        if self.returncode is None:
            ready, _, _ = select.select([self._conn], [], [], timeout)
            if not ready:
                raise subprocess.TimeoutExpired(self.args, timeout)
            self.returncode = int(self._conn.recv(64))
        return self.returncode

    def send_signal(self, sig):
        if self.poll() is None:  # an ended process's pid may be another's by now
            os.kill(self.pid, sig)

    def kill(self):
        self.send_signal(signal.SIGKILL)

    def terminate(self):
        self.send_signal(signal.SIGTERM)

    def communicate(self, timeout=None):
        """Both streams to their end and the exit status, as Popen.communicate."""
        texts = {}
        readers = [threading.Thread(target=lambda k=k, f=f: texts.__setitem__(k, f.read()), daemon=True)
                   for k, f in (("out", self.stdout), ("err", self.stderr))]
        for reader in readers:
            reader.start()
        for reader in readers:
            reader.join(timeout)
            if reader.is_alive():
                raise subprocess.TimeoutExpired(self.args, timeout)
        self.wait(timeout)
        self.stdout.close()
        self.stderr.close()
        return texts["out"], texts["err"]


def import_key(env):
    """What of an environment a Python's imports may depend on: all of it, but for pytest's PYTEST_CURRENT_TEST,
    which names the test and its phase (so it differs between a fixture and its test) and which nothing reads."""
    return frozenset((k, v) for k, v in env.items() if k != "PYTEST_CURRENT_TEST")


_servers = {}  # import_key(env): (socket path, server process), one server per environment, started at first use


def server_path(env):
    """The socket of this test process's server for `env`, started at the first call."""
    key = import_key(env)
    if key not in _servers:
        path = os.path.join(tempfile.mkdtemp(prefix="prestarted-"), "socket")
        # SIGINT at its default, as tests.conftest.with_default_sigint gives a real process: a shell's background
        # job (CI started with `&`) ignores it, and the server's forks would inherit that
        proc = subprocess.Popen([sys.executable, __file__, path], env=env, stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, text=True,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        assert proc.stdout.readline() == "ready\n", "the tests' process server did not start"
        _servers[key] = (path, proc)
    return _servers[key][0]


def forkable(argv):
    """`-c` code, or a script of this repository (its scripts/ and benchmarks/ too), not a copy elsewhere."""
    return argv[0] == "-c" or Path(argv[0]).resolve().is_relative_to(ROOT)


def popen(argv, cwd, env):
    """`python *argv` in cwd with `env`, forked from the server for `env`: a running Forked (text pipes)."""
    argv = [str(a) for a in argv]
    assert forkable(argv), f"{argv[0]} is not this repository's: start it with subprocess (module docstring)"
    return Forked(server_path(env), argv, cwd, env)


def run(argv, cwd, env, timeout):
    """popen, then communicate, as subprocess.run(capture_output=True, text=True, timeout=timeout)."""
    proc = popen(argv, cwd, env)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise
    return subprocess.CompletedProcess([sys.executable, *map(str, argv)], proc.returncode, out, err)


if __name__ == "__main__":
    _request, _fds = serve(sys.argv[1])  # returns only in a forked script process
    _code = become(_request, _fds)
    if _code is not None:
        exec(compile(_code, "<string>", "exec"), {"__name__": "__main__", "__builtins__": __builtins__})
    else:
        import runpy
        runpy.run_path(sys.argv[0], run_name="__main__")

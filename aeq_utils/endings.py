"""main()'s endings: each exception's own lines and exit code (aeq_utils.errors lists them), a full disk and
Ctrl-C likewise, never a traceback; and the signal handlers the training loop reads while it runs."""
import contextlib
import signal
import sys

from aeq_utils.atomic_files import disk_full
from aeq_utils.checkpoint import Stop
from aeq_utils.errors import EXIT_ERROR, EXIT_INTERRUPTED, Ending
from aeq_utils.mujoco_warnings import mujoco_warnings_held


@contextlib.contextmanager
def exit_codes():
    """Ends main() in the lines and exit code of what stopped it (the files written so far are kept). Installs the
    handlers of SIGTERM and Ctrl-C that the loop reads (not Ctrl-C's where it is ignored: a sweep's job stops its
    script by SIGTERM), and holds MuJoCo's warnings for the run folder, so none prints before them."""
    Stop.requested = Stop.folder = Stop.resume = None
    previous = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    signal.signal(signal.SIGTERM, Stop.handle)
    if previous[signal.SIGINT] is signal.default_int_handler:
        signal.signal(signal.SIGINT, Stop.handle)
    try:
        try:
            with mujoco_warnings_held():
                yield
        except OSError as e:  # a write that found the disk full, outside the atomic writes
            if (full := disk_full(e)) is None:
                raise
            raise full from None
    except Ending as e:
        if e.exit_code == EXIT_ERROR:
            sys.exit(e.lines())  # exit 1, the lines as SystemExit's code: a caller of main() reads them there
        print(e.lines(), file=sys.stderr)
        sys.exit(e.exit_code)
    except KeyboardInterrupt:
        print(Stop.interrupted(), file=sys.stderr)
        sys.exit(EXIT_INTERRUPTED)
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)

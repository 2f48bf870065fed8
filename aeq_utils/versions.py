"""The code, libraries and machine a run computed under: its saved flags' "versions", one entry per resume under
other ones, and the short forms the report compares. A same-seed rerun needs the same ones."""
import importlib.metadata
import os
import subprocess

from aeq_utils.console import warn

NUMERIC_LIBRARIES = ("torch", "gymnasium", "mujoco", "numpy")  # what computes a run's numbers (pinned)


def code_versions():
    """The versions of what computed a run: the numeric libraries, and the git commit of this code (with
    "-dirty" where files differ from it; None outside a git checkout)."""
    versions = {}
    for name in NUMERIC_LIBRARIES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:  # the commit alone (--match: no tag matches), "-dirty" where a tracked file differs from it
        git = subprocess.run(["git", "-C", repo, "describe", "--always", "--abbrev=12", "--dirty", "--match=-"],
                             capture_output=True, text=True, timeout=10)
        versions["commit"] = git.stdout.strip() if git.returncode == 0 else None
    except (OSError, subprocess.TimeoutExpired):
        versions["commit"] = None
    return versions


def recorded_versions(history, computed_on, resumed_at=None):
    """SavedArgs.versions: [{"from_step": 0, ...}, ...]: `history` (the resumed run's, [] for a fresh one or
    a run made before versions were recorded), one entry more when a resume (at step resumed_at) runs under other
    versions (warned: the steps after it are not those the first versions give) or on another machine
    (`computed_on`: aeq_utils.device.machine's; the checkpoint's resume warns of a device change)."""
    now = code_versions() | computed_on
    if history:
        before = {k: v for k, v in history[-1].items() if k != "from_step"}
        changed = [f"{k} {before.get(k)} -> {now[k]}" for k in NUMERIC_LIBRARIES if before.get(k) != now[k]]
        if changed:
            warn(f"resumed at step {resumed_at} under other versions ({', '.join(changed)}): the steps from here on "
                 "are not the ones the run would have taken")
        if before == now:
            return history
    return [*history, {"from_step": resumed_at or 0, **now}]


def libraries(versions):
    """The numeric libraries' versions of a run's "versions" (several where a resume changed them); () unrecorded."""
    return tuple(sorted({", ".join(f"{k} {entry.get(k)}" for k in sorted(NUMERIC_LIBRARIES))
                         for entry in versions or []}))


def machines(versions):
    """The machines of a run's "versions" ("cpu on AMD EPYC (AVX2, 1 torch thread)"; several where a resume moved
    it); () where unrecorded (runs before 2026-12)."""
    return tuple(sorted({f"{entry['device']} on {entry['cpu']} ({entry['cpu_capability']}, {entry['torch_threads']} "
                         f"torch thread{'s' if entry['torch_threads'] != 1 else ''})"
                         for entry in versions or [] if "device" in entry}))

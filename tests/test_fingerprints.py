"""Same command, same seed, the same files: the code against the fingerprints recorded from commit 38c59f2, before
aeq_utils/ was split out of the scripts (tests/fingerprints.py says what they cover), and the invariants that hold
on any machine (instruments and a resume never change a run's evaluations; each target is another run).

The default suite runs fingerprints.DEFAULT_CASES, the plain run of each script and its instrumented run resumed
(which stands for the uninterrupted instrumented run too: the recorded files are the same, and test_checkpoint.py
checks a resume against the uninterrupted run on any machine); `pytest -m fingerprints` all 16 cases (every
--q-target), as `python tests/fingerprints.py` does."""
import pytest

import fingerprints as fp


def check_against_recorded(got):
    want = fp.recorded()
    if want is None:
        pytest.skip(f"no fingerprints recorded for {fp.machine_key()} (float results differ between machine kinds)")
    assert set(got) <= set(want)
    assert [name for name in got if got[name] != want[name]] == []


@pytest.fixture(scope="module")
def got():
    return {name: fp.run_case(*fp.cases()[name]) for name in fp.DEFAULT_CASES}


def test_runs_match_the_fingerprints_recorded_before_the_refactor(got):
    check_against_recorded(got)
    # a resumed case writes the files recorded for its uninterrupted case
    check_against_recorded({name.removesuffix(fp.RESUMED): files for name, files in got.items()
                            if name.endswith(fp.RESUMED)})


def test_instruments_and_a_resume_never_change_the_run(got):
    for script in fp.SCRIPT_ARGS:
        measured = got[f"{script}/aeq+instruments{fp.RESUMED}"]
        assert measured["evaluations.csv"] == got[f"{script}/aeq"]["evaluations.csv"]
        assert set(measured) == set(fp.CSVS)


@pytest.fixture(scope="module")
def got_all(got):
    return {**got, **{name: fp.run_case(*case) for name, case in fp.cases().items() if name not in got}}


@pytest.mark.fingerprints
def test_every_case_matches_the_fingerprints(got_all):
    assert set(got_all) == set(fp.cases())
    check_against_recorded(got_all)
    for name in (n for n in got_all if n.endswith(fp.RESUMED)):  # on any machine: a resume changes no file
        assert got_all[name] == got_all[name.removesuffix(fp.RESUMED)]


@pytest.mark.fingerprints
def test_each_target_is_another_run(got_all):
    for script in fp.SCRIPT_ARGS:
        evaluations = [got_all[f"{script}/{mode}"]["evaluations.csv"] for mode in fp.MODES]
        assert len(set(evaluations)) == len(fp.MODES)

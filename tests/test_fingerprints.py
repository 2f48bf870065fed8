"""Same command, same seed, the same files: the code against the fingerprints recorded before aeq_utils/ was
split out of the scripts (tests/fingerprints.py says what they cover), and the invariants that hold on any
machine (instruments and a resume never change a run's evaluations)."""
import pytest

import fingerprints as fp


@pytest.fixture(scope="module")
def got():
    return {name: fp.run_case(*case) for name, case in fp.cases().items()}


def test_runs_match_the_fingerprints_recorded_before_the_refactor(got):
    want = fp.recorded()
    if want is None:
        pytest.skip(f"no fingerprints recorded for {fp.machine_key()} (float results differ between CPU kinds)")
    assert set(want) == set(got)
    assert [name for name in want if got[name] != want[name]] == []


def test_instruments_and_a_resume_never_change_the_run(got):
    for script in fp.SCRIPT_ARGS:
        plain = got[f"{script}/aeq"]
        assert got[f"{script}/aeq+instruments"]["evaluations.csv"] == plain["evaluations.csv"]
        assert set(got[f"{script}/aeq+instruments"]) == set(fp.CSVS)
        assert got[f"{script}/aeq+instruments+resumed"] == got[f"{script}/aeq+instruments"]


def test_each_target_is_another_run(got):
    for script in fp.SCRIPT_ARGS:
        evaluations = [got[f"{script}/{mode}"]["evaluations.csv"] for mode in fp.MODES]
        assert len(set(evaluations)) == len(fp.MODES)

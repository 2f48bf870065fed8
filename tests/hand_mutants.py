"""The one-line breaks docs/testing.md lists ("What the tests catch"), each applied in a scratch worktree of HEAD and
run against the default-suite test named to catch it: every one must fail that test.

    python tests/hand_mutants.py            # all of them (a few minutes on 2 cores)
    python tests/hand_mutants.py final      # those whose name contains "final"

A break that no longer applies (its line was edited away) is reported as such, so the list is kept in step
with the code. Commit first: the worktree is made from HEAD.
"""
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# name: (file, the line as it is, the break, the tests that must fail)
MUTANTS = {
    "final score over the first 10": (
        "aeq_utils/run_folder.py", "np.mean(list(returns)[-SCORE_WINDOW:])", "np.mean(list(returns)[:SCORE_WINDOW])",
        ["tests/test_cli.py::test_final_score_is_the_mean_of_the_last_10_evaluations"]),
    "final score over all": (
        "aeq_utils/run_folder.py", "np.mean(list(returns)[-SCORE_WINDOW:])", "np.mean(list(returns))",
        ["tests/test_cli.py::test_final_score_is_the_mean_of_the_last_10_evaluations"]),
    "actor and targets every step": (
        "aeq_td3.py", "if global_step % args.policy_frequency == 0:", "if True:",
        ["tests/test_td3_schedule.py::test_critics_every_step_actor_and_targets_every_policy_frequency_steps"]),
    "no exploration noise": (
        "aeq_td3.py", "agent.actor.action_scale * args.exploration_noise", "agent.actor.action_scale * 0.0",
        ["tests/test_td3_schedule.py::test_actions_after_learning_starts_are_the_actors_plus_exploration_noise"]),
    "a tenth of the exploration noise": (
        "aeq_td3.py", "agent.actor.action_scale * args.exploration_noise",
        "agent.actor.action_scale * args.exploration_noise * 0.1",
        ["tests/test_td3_schedule.py::test_actions_after_learning_starts_are_the_actors_plus_exploration_noise"]),
    "the actor acting from step 0": (
        "aeq_td3.py", "if global_step < args.learning_starts:", "if global_step < 0:",
        ["tests/test_td3_schedule.py::test_uniformly_random_actions_before_learning_starts_and_none_after"]),
    "evaluation on seed + 1": (
        "aeq_td3.py", "eval_env = make_env(args.env_id, args.seed + 100)()",
        "eval_env = make_env(args.env_id, args.seed + 1)()",
        ["tests/test_td3_schedule.py::test_evaluations_run_the_current_actor_on_an_env_seeded_seed_plus_100"]),
    "a theory verdict always fails": (
        "theory/tables.py", 'verdict="holds" if 0.0 <= low and high < 1.0 else "fails"', 'verdict="fails"',
        ["tests/test_theory_familiarity.py"]),
    "RF's F from U(0, 0.95]": (
        "aeq_td3.py", "familiarity = 1.0 - torch.rand_like(q_mean)",
        "familiarity = 0.95 * (1.0 - torch.rand_like(q_mean))",
        ["tests/test_target.py::test_rf_draws_f_uniform_on_0_1_per_row"]),
    "final.json kept when a resume starts": (
        "aeq_utils/training_run.py",
        'for stale in (self.folder.final_file, Path(f"{self.folder.checkpoint_file}.tmp")):',
        'for stale in (Path(f"{self.folder.checkpoint_file}.tmp"),):',
        ["tests/test_checkpoint.py::test_a_resume_of_a_finished_run_that_crashes_leaves_no_final_json"]),
    "the N - 1 standard deviation made N": (
        "aeq_td3.py", "sigma = next_q.std(dim=1, correction=1)", "sigma = next_q.std(dim=1, correction=0)",
        ["tests/test_benchmark.py::test_loop_matches_ensemble"]),
    "runs/ in .gitignore swallowing results/runs": (
        ".gitignore", "!results/runs/", "",
        ["tests/test_results.py::test_every_run_the_report_counts_is_committed_with_only_its_small_files"]),
    "a 90% interval in the report": (
        "aeq_repro/tables.py", "CONFIDENCE_LEVEL = 0.95", "CONFIDENCE_LEVEL = 0.90",
        ["tests/test_report.py::test_the_iqm_interval_is_a_95_percent_percentile_bootstrap_of_the_iqm"]),
    "no warning for a cell of two library versions": (
        "aeq_repro/report_runs.py", '"under different library versions", g.libraries',
        '"under different library versions", []',
        ["tests/test_report.py::test_a_cell_of_runs_under_other_library_versions_is_pooled_and_said"]),
    "a resume under other versions recorded as if nothing changed": (
        "aeq_utils/versions.py", "if before == now:", "if True:",
        ["tests/test_checkpoint.py::test_a_resume_under_other_library_versions_warns_and_records_them"]),
    "the report keeps the oldest try of a seed": (
        "aeq_repro/report_runs.py", "max(range(len(countable)), key=times.__getitem__)",
        "min(range(len(countable)), key=times.__getitem__)",
        ["tests/test_report.py::test_a_seed_tried_twice_reports_the_newest_try_in_one_warning_and_strict_refuses"]),
    "a crashed newer try kept over the finished older one": (
        "aeq_repro/report_runs.py", "countable = [r for r in tries if include_unfinished or r.finished] or tries",
        "countable = tries",
        ["tests/test_report.py::test_a_crashed_newer_try_leaves_the_finished_older_one_in_its_row"]),
    "a non-finite return averaged into its cell": (
        "aeq_repro/report_runs.py", "if len(nonfinite):", "if False:",
        ["tests/test_report.py::test_a_non_finite_return_leaves_its_run_out_of_its_cell_and_the_figures"]),
    "no warning for a cell of runs on two machines": (
        "aeq_repro/report_runs.py", '"on different machines", g.machines', '"on different machines", []',
        ["tests/test_report.py::"
         "test_a_cell_of_runs_made_on_other_machines_is_said_and_old_runs_without_a_machine_load"]),
    "an edited layers left to the fused kernel": (
        "aeq_utils/kernels.py", "if critics[0].fused and not fused_matches_layers(critics[0]):", "if False:",
        ["tests/test_ensemble.py::test_a_run_with_an_edited_layers_and_the_kernel_left_on_trains_layers_as_written"]),
    "a saved model without its sizes": (
        "aeq_utils/training_run.py", '"sizes": sizes}', '"sizes": {}}',
        ["tests/test_newcomer.py::test_a_model_of_a_changed_width_reloads_from_its_own_file"]),
    "a run finished whatever its final.json's step": (
        "aeq_utils/run_folder.py", "return final is not None and final.global_step == total_timesteps",
        "return final is not None",
        ["tests/test_sweep.py::test_the_sweep_and_the_report_judge_a_folder_finished_alike"]),
    "a mistyped flag given no closest flag": (
        "aeq_utils/flags.py", "difflib.get_close_matches(a, known, n=3, cutoff=0.8)", "[]",
        ["tests/test_run_safety.py::test_a_mistyped_flag_gets_the_closest_flags_not_its_value_as_a_flag"]),
    "the dry run's learning steps at the random phase's rate": (
        "aeq_repro/estimate.py", "random * random_s + learning * learning_s", "(random + learning) * random_s",
        ["tests/test_sweep.py::"
         "test_a_dry_run_gives_each_runs_expected_time_from_its_steps_left_and_the_total_for_its_jobs"]),
}


def run(name, file, line, broken, tests):
    with tempfile.TemporaryDirectory() as tmp:
        tree = Path(tmp) / "tree"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(tree), "HEAD"], check=True)
        try:
            path = tree / file
            text = path.read_text()
            if text.count(line) != 1:
                return f"no longer applies: {line!r} is not once in {file}"
            path.write_text(text.replace(line, broken))
            start = time.monotonic()
            proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-n", "0", "-p", "no:cacheprovider",
                                   *tests], cwd=tree, capture_output=True, text=True)
            outcome = "killed" if proc.returncode == 1 else f"SURVIVED (pytest exit {proc.returncode})"
            return f"{outcome} in {time.monotonic() - start:.0f} s"
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], check=True)


def main():
    only = sys.argv[1] if len(sys.argv) > 1 else ""
    results = {name: run(name, *spec) for name, spec in MUTANTS.items() if only in name}
    for name, result in results.items():
        print(f"{name}: {result}")
    sys.exit(0 if all(r.startswith("killed") for r in results.values()) else 1)


if __name__ == "__main__":
    main()

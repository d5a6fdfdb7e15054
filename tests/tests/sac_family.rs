//! The four SAC-family crates (tqc, redq, droq, aqe) on MuJoCo Hopper, as a user drives them: `--env hopper`
//! trains and saves, `--resume` continues the run from `models/latest` with its counters, and `--mode test`
//! runs the saved policy on the env it was trained on. Tiny networks and short runs: this checks the
//! plumbing, the Pendulum tests check the learning. Also the flags the family shares with `sac`.

use rlx_tests::{binary, progress, test_mode_returns};
use std::path::PathBuf;
use std::process::{Command, Output};

fn run(crate_name: &str, args: &[&str]) -> Output {
    let output = Command::new(binary(crate_name, crate_name)).args(args).output().unwrap();
    assert!(
        output.status.success(),
        "{crate_name} {args:?}\n{}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    output
}

/// The last logged value of `column` as an integer.
fn last(columns: &std::collections::BTreeMap<String, Vec<String>>, column: &str) -> u64 {
    columns[column].last().unwrap().parse().unwrap()
}

fn trains_resumes_and_tests_on_hopper(crate_name: &str, update_counter: &str) {
    let runs: PathBuf =
        std::env::temp_dir().join(format!("rlx-family-{crate_name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&runs);
    let run_dir = runs.join("placeholder/placeholder/run");
    let runs_arg = runs.to_str().unwrap();
    let small =
        ["--nr-hidden-units", "16", "--learning-starts", "1000", "--logging-frequency", "100"];
    run(
        crate_name,
        &[
            &["--env", "hopper", "--total-timesteps", "1100"],
            &small[..],
            &["--save-replay-buffer", "--runs-dir", runs_arg],
            &["--run-name", "run"],
        ]
        .concat(),
    );
    assert_eq!(last(&progress(&runs), update_counter), 100);

    // A longer budget given on the command line wins over the saved one; the counters carry on.
    let output =
        run(crate_name, &["--resume", run_dir.to_str().unwrap(), "--total-timesteps", "1200"]);
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        stdout.contains("resumed from") && stdout.contains("restored with 1100 transitions"),
        "{stdout}"
    );
    let columns = progress(&runs);
    assert_eq!(last(&columns, "global_step"), 1200);
    assert_eq!(last(&columns, update_counter), 200);

    // No --env: the model is tested on Hopper, where it was trained.
    let latest = run_dir.join("models/latest");
    let output = run(
        crate_name,
        &["--mode", "test", "--load-model", latest.to_str().unwrap(), "--nr-test-episodes", "2"],
    );
    let returns = test_mode_returns(&String::from_utf8_lossy(&output.stdout));
    assert_eq!(returns.len(), 2, "two test episodes");
    assert!(returns.iter().all(|r| r.is_finite()), "{returns:?}");
    std::fs::remove_dir_all(&runs).unwrap();
}

#[test]
fn tqc_trains_resumes_and_tests_on_hopper() {
    trains_resumes_and_tests_on_hopper("tqc", "steps/nr_updates");
}

#[test]
fn redq_trains_resumes_and_tests_on_hopper() {
    trains_resumes_and_tests_on_hopper("redq", "steps/nr_policy_updates");
}

#[test]
fn droq_trains_resumes_and_tests_on_hopper() {
    trains_resumes_and_tests_on_hopper("droq", "steps/nr_policy_updates");
}

#[test]
fn aqe_trains_resumes_and_tests_on_hopper() {
    trains_resumes_and_tests_on_hopper("aqe", "steps/nr_policy_updates");
}

/// Flags whose values are usually negative take them as typed: `--target-entropy -1` (the REDQ and DroQ papers'
/// Hopper setting), not only `--target-entropy=-1`.
#[test]
fn negative_flag_values_are_accepted() {
    for crate_name in ["sac", "tqc", "redq", "droq", "aqe"] {
        let output = run(
            crate_name,
            &[
                "--env",
                "pendulum",
                "--mode",
                "show-config",
                "--target-entropy",
                "-1",
                "--log-std-min",
                "-5",
            ],
        );
        let config: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
        // As typed on the command line (issue 24: no longer `{"Value": -1.0}`).
        assert_eq!(config["target_entropy"], serde_json::json!(-1.0), "{crate_name}");
        assert_eq!(config["log_std_min"], serde_json::json!(-5.0), "{crate_name}");
    }
}

//! Metrics logged as RL-X logs them: the entropy (not its negative) as PPO's and ESPO's
//! `loss/entropy_loss`; `q_value/q_value` the Q value the SAC family's policy loss maximises (at fresh policy
//! actions); `eval/episode_length`, `time/saving_time` and `time/logging_time_prev`. And PPO's and ESPO's
//! `--action-clipping-and-rescaling false` trains.

use rlx_tests::{binary, progress_of};
use std::path::PathBuf;
use std::process::Command;
use std::sync::atomic::{AtomicUsize, Ordering};

/// A fresh folder per run (the tests run in parallel).
fn runs_dir(name: &str) -> PathBuf {
    static RUNS: AtomicUsize = AtomicUsize::new(0);
    let n = RUNS.fetch_add(1, Ordering::Relaxed);
    let dir = std::env::temp_dir().join(format!("rlx-metrics-{name}-{}-{n}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// Trains `package` with `args` into a fresh folder and returns its progress.csv columns.
fn train(package: &str, args: &[&str]) -> std::collections::BTreeMap<String, Vec<String>> {
    let runs = runs_dir(package);
    let output = Command::new(binary(package, package))
        .args(args)
        .args(["--runs-dir", runs.to_str().unwrap(), "--run-name", "run"])
        .output()
        .expect("running the binary");
    assert!(output.status.success(), "{package}: {}", String::from_utf8_lossy(&output.stderr));
    let columns = progress_of(&runs.join("placeholder/placeholder/run"));
    let _ = std::fs::remove_dir_all(&runs);
    columns
}

fn numbers(columns: &std::collections::BTreeMap<String, Vec<String>>, name: &str) -> Vec<f64> {
    let cells = columns.get(name).unwrap_or_else(|| panic!("no column {name}"));
    cells.iter().filter(|c| !c.is_empty()).map(|c| c.parse().expect("a number")).collect()
}

/// Every row has the saving time; every row but the first the previous row's writing time.
fn assert_time_columns(columns: &std::collections::BTreeMap<String, Vec<String>>) {
    let rows = columns["global_step"].len();
    assert!(rows >= 2);
    let saving = numbers(columns, "time/saving_time");
    assert_eq!(saving.len(), rows, "time/saving_time in every row");
    assert!(saving.iter().all(|&t| (0.0..10.0).contains(&t)), "{saving:?}");
    assert_eq!(columns["time/logging_time_prev"][0], "", "no previous row at the first");
    let logging = numbers(columns, "time/logging_time_prev");
    assert_eq!(logging.len(), rows - 1);
    assert!(logging.iter().all(|&t| (0.0..10.0).contains(&t)), "{logging:?}");
}

#[test]
fn ppo_and_espo_log_the_entropy_itself_and_evaluation_lengths() {
    for package in ["ppo", "espo"] {
        let columns = train(
            package,
            &[
                "--env",
                "cartpole",
                "--total-timesteps",
                "2048",
                "--nr-steps",
                "512",
                "--nr-hidden-units",
                "16",
                "--evaluation-frequency",
                "1024",
                "--evaluation-episodes",
                "2",
            ],
        );
        // A categorical policy over CartPole's two actions: entropy in (0, ln 2].
        let entropy = numbers(&columns, "loss/entropy_loss");
        assert_eq!(entropy.len(), 4);
        assert!(
            entropy.iter().all(|&h| h > 0.0 && h <= 2f64.ln() + 1e-6),
            "{package}: {entropy:?}"
        );
        let lengths = numbers(&columns, "eval/episode_length");
        assert_eq!(lengths.len(), 2, "{package}: evaluations at 1024 and 2048");
        assert!(lengths.iter().all(|&l| (1.0..=500.0).contains(&l)), "{package}: {lengths:?}");
        assert_eq!(numbers(&columns, "eval/episode_return"), lengths, "CartPole: 1 per step");
        assert_time_columns(&columns);
    }
}

/// The policy loss is mean(alpha log pi) - Q_pi = -alpha entropy - Q_pi, with alpha before the step and
/// the entropy of the same actions: so `q_value/q_value` must be -policy_loss - alpha entropy. A Q value
/// of replayed actions (what rlx-rs logged before) does not satisfy it.
#[test]
fn sac_family_q_value_is_the_policy_losss_q() {
    for package in ["sac", "tqc", "redq", "droq", "aqe"] {
        let columns = train(
            package,
            &[
                "--env",
                "pendulum",
                "--total-timesteps",
                "620",
                "--learning-starts",
                "300",
                "--logging-frequency",
                "1",
                "--nr-hidden-units",
                "16",
                "--evaluation-frequency",
                "600",
                "--evaluation-episodes",
                "1",
            ],
        );
        let (q, loss, alpha, entropy) = (
            numbers(&columns, "q_value/q_value"),
            numbers(&columns, "loss/policy_loss"),
            numbers(&columns, "entropy/alpha"),
            numbers(&columns, "entropy/entropy"),
        );
        assert!(q.len() >= 300, "{package}: one update per logged step after learning starts");
        for i in 0..q.len() {
            let expected = -loss[i] - alpha[i] * entropy[i];
            let scale = 1.0 + expected.abs();
            assert!(
                (q[i] - expected).abs() < 1e-4 * scale,
                "{package} row {i}: q_value {} but -policy_loss - alpha entropy {expected}",
                q[i]
            );
        }
        assert_eq!(numbers(&columns, "eval/episode_length"), [200.0], "{package}: Pendulum's 200");
        assert_time_columns(&columns);
    }
}

/// TD3's policy loss is -mean min_j Q_j(s, mu(s)) and `q_value/q_value` that Q (RL-X's), logged on the
/// delayed (policy) steps only: every other logged step has a critic loss and no policy loss.
#[test]
fn td3_q_value_is_minus_its_policy_loss_on_policy_steps() {
    let args = ["--env", "pendulum", "--total-timesteps", "620", "--learning-starts", "300"];
    let per_step = ["--logging-frequency", "1", "--nr-hidden-units", "16"];
    let evaluation = ["--evaluation-frequency", "600", "--evaluation-episodes", "1"];
    let columns = train("td3", &[&args[..], &per_step, &evaluation].concat());
    let (q_loss, policy_loss) = (&columns["loss/q_loss"], &columns["loss/policy_loss"]);
    let updated: Vec<usize> = (0..q_loss.len()).filter(|&i| !q_loss[i].is_empty()).collect();
    assert!(updated.len() >= 300, "a critic step per logged step after learning starts");
    let with_policy: Vec<usize> =
        updated.iter().copied().filter(|&i| !policy_loss[i].is_empty()).collect();
    assert_eq!(with_policy.len(), updated.len() / 2, "policy delay 2");
    assert!(with_policy.windows(2).all(|w| w[1] - w[0] == 2), "every second step");
    for &i in &with_policy {
        let (q, loss): (f64, f64) =
            (columns["q_value/q_value"][i].parse().unwrap(), policy_loss[i].parse().unwrap());
        assert!(
            (q + loss).abs() < 1e-6 * (1.0 + q.abs()),
            "row {i}: q_value {q}, policy_loss {loss}"
        );
    }
    assert_eq!(numbers(&columns, "eval/episode_length"), [200.0], "Pendulum's 200");
    assert_time_columns(&columns);
}

#[test]
fn ppo_and_espo_train_without_action_clipping_and_rescaling() {
    for package in ["ppo", "espo"] {
        let columns = train(
            package,
            &[
                "--env",
                "pendulum",
                "--action-clipping-and-rescaling",
                "false",
                "--total-timesteps",
                "1024",
                "--nr-steps",
                "512",
                "--nr-hidden-units",
                "16",
            ],
        );
        assert_eq!(numbers(&columns, "global_step"), [512.0, 1024.0], "{package}");
    }
}

//! The command line as a new user meets it: every binary refuses bad values with one `error:` line that
//! names the flag or file and what would be right (exit status 2 for usage, 1 at run time), never a panic,
//! and leaves no run folder behind; the `--mode`, `--resume` and `--load-model` combinations do what their
//! names say.

use rlx_tests::{binary, run_envs};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

const ALGORITHMS: [&str; 11] =
    ["sac", "tqc", "redq", "droq", "aqe", "td3", "crossq", "dqn", "ppo", "espo", "mpo"];

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rlx-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn run(algorithm: &str, args: &[&str]) -> Output {
    Command::new(binary(algorithm, algorithm)).args(args).output().expect("running the binary")
}

/// Runs `algorithm` with `args` in a fresh runs folder and checks the refusal: status 1 or 2, no panic, one
/// `error:` line holding every one of `expected`, and no run folder created.
fn refused(algorithm: &str, args: &[&str], expected: &[&str]) {
    let runs = scratch(&format!("refused-{algorithm}"));
    let mut all = vec!["--runs-dir", runs.to_str().unwrap(), "--run-name", "run"];
    all.extend_from_slice(args);
    let output = run(algorithm, &all);
    let (stdout, stderr) =
        (String::from_utf8_lossy(&output.stdout), String::from_utf8_lossy(&output.stderr));
    let status = output.status.code();
    assert!(
        matches!(status, Some(1) | Some(2)),
        "{algorithm} {args:?}: status {status:?}\n{stderr}"
    );
    assert!(
        !stdout.contains("panicked") && !stderr.contains("panicked"),
        "{algorithm} {args:?} panicked:\n{stderr}"
    );
    let errors: Vec<&str> = stderr.lines().filter(|l| l.starts_with("error:")).collect();
    assert_eq!(errors.len(), 1, "{algorithm} {args:?}: one error line, not:\n{stderr}");
    for word in expected {
        assert!(
            errors[0].contains(word),
            "{algorithm} {args:?}: `{word}` missing from\n{}",
            errors[0]
        );
    }
    assert!(!runs.join("placeholder").exists(), "{algorithm} {args:?} left a run folder behind");
}

#[test]
fn every_binary_refuses_values_that_make_no_sense() {
    for algorithm in ALGORITHMS {
        let learning_rate =
            if algorithm == "mpo" { "--agent-learning-rate" } else { "--learning-rate" };
        let learning_rate_zero = format!("{learning_rate}=0");
        let hidden_units =
            if algorithm == "crossq" { "--critic-nr-hidden-units" } else { "--nr-hidden-units" };
        let cases: Vec<(Vec<&str>, Vec<&str>)> = vec![
            (vec![hidden_units, "0"], vec![hidden_units, "0"]),
            (vec!["--total-timesteps", "0"], vec!["--total-timesteps"]),
            (vec![learning_rate, "-1"], vec![learning_rate, "above 0"]),
            (vec![&learning_rate_zero], vec![learning_rate, "above 0"]),
            (vec!["--gamma", "2"], vec!["--gamma", "from 0 to 1"]),
            (vec!["--evaluation-episodes", "0"], vec!["--evaluation-episodes"]),
            (vec!["--evaluation-frequency", "0"], vec!["--evaluation-frequency", "-1 for never"]),
            (vec!["--nr-test-episodes", "0"], vec!["--nr-test-episodes"]),
            (vec!["--threads", "0"], vec!["--threads"]),
            (vec!["--step-timeout", "1e20"], vec!["--step-timeout", "over a year"]),
            (vec!["--step-timeout", "1e-10"], vec!["--step-timeout", "0.001 s"]),
            (vec!["--step-timeout", "-1"], vec!["--step-timeout", "seconds >= 0"]),
            (vec!["--socket-max-values", "0"], vec!["--socket-max-values"]),
            (vec!["--env", "cartpool"], vec!["cartpool", "known envs"]),
            (vec!["--evn", "pendulum"], vec!["--evn", "did you mean '--env'"]),
            (vec!["--mode", "test"], vec!["--load-model"]),
            (vec!["--load-model", "/nonexistent/models/best"], vec!["/nonexistent/models/best"]),
            (vec!["--resume", "/nonexistent/run"], vec!["/nonexistent/run", "not a run folder"]),
            (
                vec!["--mode", "test", "--resume", "/nonexistent/run"],
                vec!["--load-model", "--resume"],
            ),
        ];
        for (args, expected) in cases {
            // Pendulum builds in milliseconds; cases about the env name their own.
            let small_env = if algorithm == "dqn" { "cartpole" } else { "pendulum" };
            let mut all = if args.contains(&"--env") { vec![] } else { vec!["--env", small_env] };
            all.extend(args.iter().copied());
            refused(algorithm, &all, &expected);
        }
    }
}

#[test]
fn off_policy_binaries_refuse_their_contradictions() {
    for algorithm in ["sac", "tqc", "redq", "droq", "aqe", "td3", "crossq", "mpo"] {
        let pendulum = |extra: &[&'static str]| [&["--env", "pendulum"][..], extra].concat();
        refused(algorithm, &pendulum(&["--batch-size", "0"]), &["--batch-size"]);
        refused(
            algorithm,
            &pendulum(&["--buffer-size", "10", "--batch-size", "64"]),
            &["--buffer-size (10)", "--batch-size 64"],
        );
        refused(algorithm, &["--env", "cartpole"], &["CartPole-v1", "continuous"]);
        if !["mpo", "crossq"].contains(&algorithm) {
            refused(algorithm, &pendulum(&["--tau", "0"]), &["--tau", "above 0"]);
        }
        if !["mpo", "td3"].contains(&algorithm) {
            refused(
                algorithm,
                &pendulum(&["--log-std-min", "5"]),
                &["--log-std-min (5)", "--log-std-max (2)"],
            );
            refused(
                algorithm,
                &pendulum(&["--target-entropy", "lots"]),
                &["--target-entropy", "auto"],
            );
        }
    }
    refused(
        "tqc",
        &["--env", "pendulum", "--nr-dropped-atoms-per-net", "25"],
        &["--nr-dropped-atoms-per-net (25)"],
    );
    refused(
        "redq",
        &["--env", "pendulum", "--in-target-minimization-size", "11"],
        &["--in-target-minimization-size (11)", "--ensemble-size"],
    );
    refused("td3", &["--env", "pendulum", "--policy-delay", "0"], &["--policy-delay"]);
    refused(
        "crossq",
        &["--env", "pendulum", "--critic-adam-b1", "1"],
        &["--critic-adam-b1", "[0, 1)"],
    );
    refused("dqn", &["--env", "cartpole", "--batch-size", "0"], &["--batch-size"]);
    refused(
        "dqn",
        &["--env", "cartpole", "--buffer-size", "10", "--batch-size", "64"],
        &["--buffer-size (10)", "--batch-size 64"],
    );
    refused(
        "dqn",
        &["--env", "cartpole", "--epsilon-start", "2"],
        &["--epsilon-start", "from 0 to 1"],
    );
    refused("dqn", &["--env", "cartpole", "--update-frequency", "0"], &["--update-frequency"]);
    refused("dqn", &["--env", "pendulum"], &["Pendulum-v1", "discrete"]);
    refused("td3", &["--env", "pendulum", "--smoothing-epsilon", "-0.1"], &["--smoothing-epsilon"]);
    refused("droq", &["--env", "pendulum", "--dropout-rate", "1"], &["--dropout-rate", "[0, 1)"]);
    refused(
        "aqe",
        &["--env", "pendulum", "--nr-dropped-q-values", "20"],
        &["--nr-dropped-q-values (20)"],
    );
    refused(
        "mpo",
        &["--env", "pendulum", "--v-min", "5", "--v-max", "1"],
        &["--v-min (5)", "--v-max (1)"],
    );
    refused(
        "mpo",
        &["--env", "pendulum", "--epsilon-non-parametric", "0"],
        &["--epsilon-non-parametric", "above 0"],
    );
}

#[test]
fn on_policy_binaries_refuse_their_contradictions() {
    for algorithm in ["ppo", "espo"] {
        let pendulum = |extra: &[&'static str]| [&["--env", "pendulum"][..], extra].concat();
        refused(algorithm, &pendulum(&["--gae-lambda", "5"]), &["--gae-lambda", "from 0 to 1"]);
        refused(algorithm, &pendulum(&["--max-grad-norm", "0"]), &["--max-grad-norm", "above 0"]);
        refused(algorithm, &pendulum(&["--std-dev", "0"]), &["--std-dev", "above 0"]);
        refused(algorithm, &pendulum(&["--entropy-coef", "-1"]), &["--entropy-coef", "at least 0"]);
        refused(algorithm, &pendulum(&["--minibatch-size", "0"]), &["--minibatch-size"]);
        refused(
            algorithm,
            &pendulum(&["--nr-steps", "10", "--minibatch-size", "64"]),
            &["--minibatch-size (64)", "10 x 1"],
        );
    }
    refused("ppo", &["--env", "pendulum", "--clip-range=-0.5"], &["--clip-range", "above 0"]);
    refused(
        "espo",
        &["--env", "pendulum", "--max-ratio-delta", "0"],
        &["--max-ratio-delta", "above 0"],
    );
}

/// A tiny sac run on Pendulum with a latest checkpoint and a best model.
fn trained_sac_run(runs: &Path) -> PathBuf {
    let output = run(
        "sac",
        &[
            "--runs-dir",
            runs.to_str().unwrap(),
            "--run-name",
            "run",
            "--env",
            "pendulum",
            "--total-timesteps",
            "600",
            "--learning-starts",
            "300",
            "--nr-hidden-units",
            "16",
            "--batch-size",
            "32",
            "--logging-frequency",
            "300",
        ],
    );
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    runs.join("placeholder/placeholder/run")
}

fn config_of(output: &Output) -> serde_json::Value {
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    serde_json::from_slice(&output.stdout).expect("show-config prints JSON")
}

#[test]
fn mode_resume_and_load_model_do_what_their_names_say() {
    let runs = scratch("combinations");
    let run_dir = trained_sac_run(&runs);
    let run_text = run_dir.to_str().unwrap();
    let (best, latest) = (run_dir.join("models/best"), run_dir.join("models/latest"));
    let files = |dir: &Path| -> Vec<String> {
        let mut names: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        names
    };
    let before = (files(&run_dir), std::fs::read(run_dir.join("progress.csv")).unwrap());

    // show-config with --resume prints the resumed configuration and runs nothing.
    let config = config_of(&run(
        "sac",
        &["--mode", "show-config", "--resume", run_text, "--save-latest-frequency", "123"],
    ));
    assert_eq!(config["mode"], "show-config");
    assert_eq!(config["env"], "pendulum");
    assert_eq!(config["total_timesteps"], 600);
    assert_eq!(config["save_latest_frequency"], 123, "run-time flags given with --resume apply");
    assert_eq!(
        (files(&run_dir), std::fs::read(run_dir.join("progress.csv")).unwrap()),
        before,
        "nothing written"
    );

    // Flags that would make it another run are refused; the same env by its other name is fine.
    refused(
        "sac",
        &["--resume", run_text, "--env", "hopper"],
        &["--env cannot change", "pendulum"],
    );
    refused("sac", &["--resume", run_text, "--seed", "9"], &["--seed cannot change"]);
    let config = config_of(&run(
        "sac",
        &["--mode", "show-config", "--resume", run_text, "--env", "Pendulum-v1"],
    ));
    assert_eq!(config["env"], "pendulum");

    // --mode test with --resume is a contradiction, with the way out named.
    refused("sac", &["--mode", "test", "--resume", run_text], &["--load-model", "models/latest"]);

    // Wrong folders: the run folder to --load-model, a model folder to --resume.
    refused(
        "sac",
        &["--mode", "test", "--load-model", run_text],
        &["is a run folder", "models/best"],
    );
    refused("sac", &["--resume", latest.to_str().unwrap()], &["not a run folder", run_text]);

    // Another algorithm's model: named, with the binary that loads it.
    for algorithm in ["tqc", "td3", "dqn", "ppo", "mpo"] {
        refused(
            algorithm,
            &["--mode", "test", "--load-model", best.to_str().unwrap()],
            &["holds a sac model", "use `sac`"],
        );
    }

    // Training from a model without --env trains on the model's env (the default would be Humanoid).
    let config =
        config_of(&run("sac", &["--mode", "show-config", "--load-model", best.to_str().unwrap()]));
    assert_eq!(config["env"], "Pendulum-v1");
    assert_eq!(config["nr_hidden_units"], 16, "the model's hyperparameters");
    let more = scratch("from-model");
    let output = run(
        "sac",
        &[
            "--runs-dir",
            more.to_str().unwrap(),
            "--load-model",
            best.to_str().unwrap(),
            "--total-timesteps",
            "400",
            "--learning-starts",
            "300",
        ],
    );
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    // --mode test writes nothing and tests the model on its env.
    let output = run(
        "sac",
        &["--mode", "test", "--load-model", best.to_str().unwrap(), "--nr-test-episodes", "1"],
    );
    assert!(
        output.status.success()
            && String::from_utf8_lossy(&output.stdout).contains("Episode 1 - Return")
    );
    for dir in [runs, more] {
        std::fs::remove_dir_all(dir).unwrap();
    }
}

#[test]
fn every_binary_has_a_version_and_a_help_that_hides_no_frozen_defaults() {
    for algorithm in ALGORITHMS {
        let version = run(algorithm, &["--version"]);
        assert!(
            version.status.success()
                && String::from_utf8_lossy(&version.stdout).starts_with(algorithm)
        );
        let help = String::from_utf8_lossy(&run(algorithm, &["--help"]).stdout).into_owned();
        let run_name =
            help.split("--run-name").nth(1).unwrap().split("--").next().unwrap().to_string();
        assert!(
            !run_name.contains("[default:"),
            "{algorithm}: the run name's default is the start time, not a fixed value"
        );
    }
    let version = run_envs(&["--version"]);
    assert!(
        version.status.success() && String::from_utf8_lossy(&version.stdout).starts_with("envs")
    );
}

#[test]
fn envs_list_survives_a_reader_that_stops_early_and_lists_the_socket_env() {
    for _ in 0..20 {
        let mut child = Command::new(binary("envs", "envs"))
            .arg("list")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let mut first = [0u8; 8];
        std::io::Read::read_exact(child.stdout.as_mut().unwrap(), &mut first).unwrap();
        drop(child.stdout.take());
        let output = child.wait_with_output().unwrap();
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(!stderr.contains("panicked"), "{stderr}");
        assert!(
            output.status.success() || output.status.code().is_none(),
            "{:?} {stderr}",
            output.status
        );
    }
    let listing = String::from_utf8(run_envs(&["list"]).stdout).unwrap();
    assert!(listing.lines().any(|l| l.starts_with("socket")), "{listing}");
}

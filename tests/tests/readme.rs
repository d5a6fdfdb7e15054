//! Every command in README.md and the crate READMEs runs as written, with a small budget: training runs stop
//! after a few hundred env steps (a few dozen updates) or one iteration, so that the test-mode commands after
//! them find the models they name. Commands that need something this test cannot give are listed with the
//! test that covers them; the scripts are checked to exist and parse.

use rlx_tests::{binary, workspace_root};
use std::collections::HashMap;
use std::path::PathBuf;
use std::process::Command;

/// The shell lines of a Markdown file's bash blocks, continuations joined, comments and `scripts/setup &&`
/// (which CI has run) dropped.
fn commands(markdown: &str) -> Vec<String> {
    let mut lines = Vec::new();
    let mut in_bash = false;
    let mut pending = String::new();
    for line in markdown.lines() {
        if line.starts_with("```") {
            in_bash = !in_bash && line.trim_start_matches('`').trim() == "bash";
            continue;
        }
        if !in_bash {
            continue;
        }
        let code = match line.find(" #") {
            Some(i) if !line[..i].contains('\'') || line[..i].matches('\'').count() % 2 == 0 => {
                &line[..i]
            }
            _ => line,
        };
        let code = code.trim_end();
        if let Some(start) = code.strip_suffix('\\') {
            pending.push_str(start);
            continue;
        }
        pending.push_str(code);
        let command = pending.trim().trim_start_matches("scripts/setup && ").to_string();
        if !command.is_empty() {
            lines.push(command);
        }
        pending.clear();
    }
    lines
}

/// Splits a command line into words, keeping '...' together.
fn words(command: &str) -> Vec<String> {
    let (mut words, mut word, mut quoted) = (Vec::new(), String::new(), false);
    for c in command.chars() {
        match c {
            '\'' => quoted = !quoted,
            ' ' if !quoted => {
                if !word.is_empty() {
                    words.push(std::mem::take(&mut word));
                }
            }
            _ => word.push(c),
        }
    }
    if !word.is_empty() {
        words.push(word);
    }
    words
}

fn value_of<'a>(args: &'a [String], flag: &str) -> Option<&'a str> {
    args.iter().position(|a| a == flag).and_then(|i| args.get(i + 1)).map(String::as_str)
}

/// Sets `flag` to `value`, replacing the one given or adding it.
fn set(args: &mut Vec<String>, flag: &str, value: String) {
    match args.iter().position(|a| a == flag) {
        Some(i) => args[i + 1] = value,
        None => args.extend([flag.to_string(), value]),
    }
}

const ON_POLICY: [&str; 2] = ["ppo", "espo"];

#[test]
fn every_readme_command_runs_as_written_with_a_small_budget() {
    let root = workspace_root();
    let scratch = std::env::temp_dir().join(format!("rlx-readme-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&scratch);
    std::fs::create_dir_all(&scratch).unwrap();
    // `envs trace ... --actions a.jsonl`: a file of CartPole actions to trace.
    std::fs::write(scratch.join("a.jsonl"), "[0]\n[1]\n[1]\n[0]\n").unwrap();
    let mut readmes = vec![root.join("README.md")];
    for crate_name in
        ["sac", "tqc", "redq", "droq", "aqe", "td3", "crossq", "dqn", "ppo", "espo", "mpo"]
    {
        readmes.push(root.join(crate_name).join("README.md"));
    }
    // The last run folder each (crate, env) trained, for the `<run>` of the test-mode commands after it.
    let mut trained: HashMap<(String, String), PathBuf> = HashMap::new();
    let (mut ran, mut skipped) = (0, Vec::new());
    for readme in &readmes {
        for command in commands(&std::fs::read_to_string(readme).unwrap()) {
            let what = format!("{}: {command}", readme.strip_prefix(&root).unwrap().display());
            let all = words(&command);
            if all[0].starts_with("scripts/") {
                let script = root.join(&all[0]);
                let status = Command::new("bash").arg("-n").arg(&script).status().unwrap();
                assert!(status.success(), "{what}: {} does not parse", script.display());
                continue;
            }
            if command.contains("socket") {
                skipped.push(format!("{what} (needs a client: tests/tests/socket.rs)"));
                continue;
            }
            if command.contains("--features atari") {
                skipped.push(format!(
                    "{what} (an iteration of the Atari CNN takes minutes: tests/tests/atari.rs)"
                ));
                continue;
            }
            if all[0] != "cargo" {
                skipped.push(format!(
                    "{what} (not a cargo command: tests/tests/socket.rs runs the Python client)"
                ));
                continue;
            }
            let package = value_of(&all, "-p").expect("cargo run -p <crate>").to_string();
            let separator = all.iter().position(|a| a == "--").expect("cargo run ... -- <args>");
            let mut args: Vec<String> = all[separator + 1..].to_vec();
            let training =
                package != "envs" && !args.iter().any(|a| a == "--help" || a == "--mode");
            if training {
                let run_name = format!("readme-{ran}");
                let env = value_of(&args, "--env").unwrap_or("humanoid").to_string();
                if ON_POLICY.contains(&package.as_str()) {
                    set(&mut args, "--total-timesteps", "1".into()); // one iteration
                } else {
                    let given = |flag: &str, default: u64| {
                        value_of(&args, flag).map_or(default, |v| v.parse().unwrap())
                    };
                    let (total, starts) =
                        (given("--total-timesteps", u64::MAX), given("--learning-starts", 5000));
                    set(&mut args, "--total-timesteps", total.min(600).to_string());
                    set(&mut args, "--learning-starts", starts.min(550).to_string());
                }
                args.extend([
                    "--runs-dir".into(),
                    scratch.join("runs").to_string_lossy().into_owned(),
                ]);
                args.extend(["--run-name".into(), run_name.clone()]);
                trained.insert(
                    (package.clone(), env),
                    scratch.join("runs/placeholder/placeholder").join(run_name),
                );
            }
            if let Some(i) = args.iter().position(|a| a.contains("<run>")) {
                let env =
                    value_of(&args, "--env").expect("a test command names its env").to_string();
                let run = trained
                    .get(&(package.clone(), env))
                    .unwrap_or_else(|| panic!("{what}: no run trained before it"));
                args[i] =
                    args[i].replace("runs/placeholder/placeholder/<run>", run.to_str().unwrap());
                // models/best is written when an episode ends after learning started, which a budget of a
                // few dozen updates may not see; models/latest always is.
                if !PathBuf::from(&args[i]).exists() {
                    args[i] = args[i].replace("models/best", "models/latest");
                }
            }
            let output = Command::new(binary(&package, &package))
                .args(&args)
                .current_dir(&scratch)
                .output()
                .unwrap();
            assert!(
                output.status.success(),
                "{what}\nran as: {package} {}\n{}",
                args.join(" "),
                String::from_utf8_lossy(&output.stderr)
            );
            ran += 1;
        }
    }
    assert!(ran >= 30, "only {ran} commands ran");
    for line in &skipped {
        eprintln!("skipped: {line}");
    }
    assert!(skipped.len() <= 5, "{skipped:#?}");
    let _ = std::fs::remove_dir_all(&scratch);
}

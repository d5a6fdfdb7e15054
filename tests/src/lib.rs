//! Helpers for the workspace's end-to-end tests (in `tests/tests/`), which run the binaries as a user would.

use std::path::PathBuf;
use std::process::{Command, Output};
use std::sync::Once;

static BUILD: Once = Once::new();

/// The root of the workspace.
pub fn workspace_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Path of binary `bin` of package `package`, built first (in the profile these tests run in) so a test
/// never runs a stale binary. Cargo builds no binaries of other packages for a crate's tests by itself.
pub fn binary(package: &str, bin: &str) -> PathBuf {
    let test_exe = std::env::current_exe().expect("path of the test binary");
    // target/<profile>/deps/<test> -> target/<profile>
    let profile_dir = test_exe
        .parent()
        .and_then(|deps| deps.parent())
        .expect("test binaries live in target/<profile>/deps")
        .to_path_buf();
    let release = profile_dir.file_name().is_some_and(|n| n == "release");
    BUILD.call_once(|| {
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let mut build = Command::new(cargo);
        build
            .current_dir(workspace_root())
            .args(["build", "--quiet", "--workspace", "--bins"]);
        if release {
            build.arg("--release");
        }
        let status = build.status().expect("running cargo build");
        assert!(
            status.success(),
            "cargo build of the workspace's binaries failed"
        );
    });
    let path = profile_dir.join(bin);
    assert!(
        path.exists(),
        "{} was not built by package {package}",
        path.display()
    );
    path
}

/// Runs `envs` with `args` and returns its output.
pub fn run_envs(args: &[&str]) -> Output {
    Command::new(binary("envs", "envs"))
        .args(args)
        .output()
        .expect("running envs")
}

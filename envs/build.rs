//! Embeds the MuJoCo library folder (set in .cargo/config.toml) as an rpath of every binary and test of this
//! crate, so they run without LD_LIBRARY_PATH. A build script, not rustflags: an environment RUSTFLAGS would
//! replace config rustflags and drop the rpath.
//!
//! With the `atari` feature it also compiles the Arcade Learning Environment (the C++ sources
//! `scripts/setup` puts in third_party/ale) and the C shim `src/atari/shim.cpp` into a static library.
fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
    #[cfg(feature = "atari")]
    atari::build();
}

#[cfg(feature = "atari")]
mod atari {
    use std::path::{Path, PathBuf};

    pub fn build() {
        let manifest = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap());
        let ale = manifest.join("../third_party/ale");
        let sources = ale.join("src/ale");
        println!("cargo::rerun-if-changed=src/atari/shim.cpp");
        println!("cargo::rerun-if-changed={}", ale.display());
        let version = std::fs::read_to_string(ale.join("version.txt")).unwrap_or_else(|_| {
            panic!(
                "the `atari` feature needs the ALE sources in {}: run scripts/setup first",
                ale.display()
            )
        });
        let version = version.trim();
        let parts: Vec<&str> = version.split('.').collect();
        // ALE's CMake build fills version.hpp.in; do the same into OUT_DIR.
        let out = PathBuf::from(std::env::var("OUT_DIR").unwrap());
        let header = std::fs::read_to_string(sources.join("version.hpp.in"))
            .unwrap()
            .replace("@ALE_VERSION@", version)
            .replace("@ALE_VERSION_MAJOR@", parts[0])
            .replace("@ALE_VERSION_MINOR@", parts.get(1).unwrap_or(&"0"))
            .replace("@ALE_VERSION_PATCH@", parts.get(2).unwrap_or(&"0"))
            .replace("@ALE_VERSION_GIT_SHA@", "");
        std::fs::write(out.join("version.hpp"), header).unwrap();

        let mut files =
            vec![sources.join("ale_interface.cpp"), manifest.join("src/atari/shim.cpp")];
        for dir in ["common", "emucore", "environment", "games"] {
            collect_sources(&sources.join(dir), &mut files);
        }
        cc::Build::new()
            .cpp(true)
            .std("c++17")
            .include(ale.join("src"))
            .include(&out)
            .files(&files)
            .warnings(false)
            .flag_if_supported("-w")
            .compile("rlx_ale");
        println!("cargo::rustc-link-lib=z");
        println!("cargo::rustc-link-lib=pthread");
    }

    fn collect_sources(dir: &Path, files: &mut Vec<PathBuf>) {
        let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
            .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
            .map(|e| e.unwrap().path())
            .collect();
        entries.sort();
        for path in entries {
            if path.is_dir() {
                collect_sources(&path, files);
            } else if matches!(path.extension().and_then(|e| e.to_str()), Some("cpp" | "cxx")) {
                files.push(path);
            }
        }
    }
}

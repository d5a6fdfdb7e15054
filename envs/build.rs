//! Embeds the MuJoCo library folder (set in .cargo/config.toml) as an rpath of every binary and test of this
//! crate, so they run without LD_LIBRARY_PATH. A build script, not rustflags: an environment RUSTFLAGS would
//! replace config rustflags and drop the rpath.
fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
}

//! Embeds the MuJoCo library folder (set in .cargo/config.toml) as an rpath of this crate's binary and
//! tests, so they run without LD_LIBRARY_PATH. Each crate that links `envs` needs its own copy: a
//! dependency's build script cannot add link arguments to its dependents.
fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
}

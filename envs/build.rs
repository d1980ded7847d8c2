//! With the `mujoco` feature: puts the folder of the MuJoCo library the build links
//! (`MUJOCO_DYNAMIC_LINK_DIR`, from `envs/mujoco/setup.sh`) into the rpath of this
//! package's tests, examples and benches, so they find `libmujoco.so.3.17.0` at run time
//! without LD_LIBRARY_PATH. (`cli/build.rs` does the same for the `polyc` binary.)
fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if std::env::var_os("CARGO_FEATURE_MUJOCO").is_some() {
        if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
            println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
        }
    }
}

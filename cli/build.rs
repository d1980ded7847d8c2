//! With the `mujoco` feature: puts the folder of the MuJoCo library the build links
//! (`MUJOCO_DYNAMIC_LINK_DIR`, from `envs/mujoco/setup.sh`) into the `polyc` binary's
//! rpath, so it finds `libmujoco.so.3.17.0` at run time without LD_LIBRARY_PATH.
//! (`envs/build.rs` does the same for the tests of polyc-envs.)
fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if std::env::var_os("CARGO_FEATURE_MUJOCO").is_some() {
        if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
            println!("cargo::rustc-link-arg-bins=-Wl,-rpath,{dir}");
        }
    }
}

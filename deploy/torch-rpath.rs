//! Build script shared by every crate that links libtorch (`build = "../deploy/torch-rpath.rs"`).
//!
//! torch-sys tells its direct dependents where libtorch lives (`DEP_TCH_LIBTORCH_LIB`); we bake that
//! directory into the binaries' rpath so that they run without `LD_LIBRARY_PATH`. When the libtorch
//! in use has CUDA support, `libtorch_cuda.so` is linked with `--no-as-needed`: otherwise the linker
//! drops it (nothing references it by symbol) and `tch::Cuda::is_available()` is false on a GPU box.
/// The rpath (and CUDA link) lines; `pub` for `nets/build.rs`, which runs it as a module before
/// compiling nets' kernels.
pub fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    if let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        // Resolve the repository's `.libtorch` link so binaries keep working if it is re-pointed.
        let lib_dir = std::fs::canonicalize(&lib).unwrap_or_else(|_| std::path::PathBuf::from(&lib));
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib_dir.display());
        let lib_dir = lib_dir.as_path();
        let cuda_libs = lib_dir.join("../../nvidia/cusparse");
        // Watch only a path that exists: cargo reruns a build script whose watched path is missing
        // on every build, which recompiled every libtorch crate at each `deploy/launch.sh`.
        if cuda_libs.exists() {
            println!("cargo:rerun-if-changed={}", cuda_libs.display());
        } else {
            println!("cargo:rerun-if-changed={}", lib_dir.display());
        }
        if lib_dir.join("libtorch_cuda.so").exists() && cuda_libs.exists() {
            println!("cargo:rustc-link-arg=-Wl,--no-as-needed,-ltorch_cuda,-ltorch,--as-needed");
        }
    }
}

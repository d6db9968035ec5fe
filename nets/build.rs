//! nets' build script: the rpath every libtorch crate gets (`deploy/torch-rpath.rs`), then the fused
//! kernels of `csrc/` (see `src/kernels.rs`) compiled against the headers of the libtorch torch-sys
//! links, with its C++ standard and ABI.

#[path = "../deploy/torch-rpath.rs"]
mod rpath;

use std::path::PathBuf;

fn main() {
    rpath::main();
    let source = "csrc/masked_batch_norm.cpp";
    println!("cargo:rerun-if-changed={source}");
    println!("cargo:rerun-if-env-changed=LIBTORCH_INCLUDE");
    println!("cargo:rerun-if-env-changed=LIBTORCH_CXX11_ABI");
    let lib =
        std::env::var("DEP_TCH_LIBTORCH_LIB").expect("torch-sys reports where libtorch is (DEP_TCH_LIBTORCH_LIB)");
    // torch-sys's own rule: LIBTORCH_INCLUDE, else the directory above the library's.
    let root = std::env::var("LIBTORCH_INCLUDE")
        .map(PathBuf::from)
        .unwrap_or_else(|_| PathBuf::from(&lib).parent().expect("libtorch's lib directory has a parent").to_path_buf());
    let abi = std::env::var("LIBTORCH_CXX11_ABI").unwrap_or_else(|_| "1".to_string());
    cc::Build::new()
        .cpp(true)
        .pic(true)
        // The kernel is the hot path of every training update: optimised in dev builds too.
        .opt_level(3)
        .warnings(false)
        .include(root.join("include"))
        .include(root.join("include/torch/csrc/api/include"))
        .flag("-std=c++20")
        .flag(format!("-D_GLIBCXX_USE_CXX11_ABI={abi}"))
        .flag("-DGLOG_USE_GLOG_EXPORT")
        .file(source)
        .compile("pointseek_kernels");
}

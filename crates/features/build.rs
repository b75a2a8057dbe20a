//! Build script.
//!
//! * When the `nn` feature is on, give test binaries of this crate an rpath to libtorch
//!   (exported by `torch-sys` as `DEP_TCH_LIBTORCH_LIB`), so they run without
//!   `LD_LIBRARY_PATH`.
//! * Also with `nn`: compile `csrc/shim.cpp` (C++17), the C entry points of the libtorch
//!   operators that tch does not bind (int8 and fused convolutions, CPU autocast; see that
//!   file and `src/shim.rs`). The
//!   libtorch headers are found the way torch-sys finds them: `LIBTORCH_INCLUDE` or `LIBTORCH`
//!   (`<dir>/include` and `<dir>/include/torch/csrc/api/include`), else next to the library
//!   directory torch-sys reports; the C++11 ABI flag is `LIBTORCH_CXX11_ABI` (default 1, as in
//!   torch-sys). libtorch itself is linked by torch-sys.
use std::path::PathBuf;

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-changed=csrc/shim.cpp");
    for v in ["LIBTORCH", "LIBTORCH_INCLUDE", "LIBTORCH_CXX11_ABI"] {
        println!("cargo:rerun-if-env-changed={v}");
    }
    let lib = std::env::var("DEP_TCH_LIBTORCH_LIB").ok();
    if let Some(lib) = &lib {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
    }
    if std::env::var_os("CARGO_FEATURE_NN").is_none() {
        return;
    }
    let root = std::env::var("LIBTORCH_INCLUDE")
        .or_else(|_| std::env::var("LIBTORCH"))
        .map(PathBuf::from)
        .ok()
        .or_else(|| {
            lib.as_ref()
                .and_then(|l| PathBuf::from(l).parent().map(PathBuf::from))
        });
    let Some(root) = root else {
        // The `nn` feature needs libtorch anyway; torch-sys found it, so this is unexpected.
        panic!("int8 shim: libtorch headers not found; set LIBTORCH (as for torch-sys)");
    };
    let abi = std::env::var("LIBTORCH_CXX11_ABI").unwrap_or_else(|_| "1".to_owned());
    cc::Build::new()
        .cpp(true)
        .pic(true)
        .std("c++17")
        .file("csrc/shim.cpp")
        .include(root.join("include"))
        .include(root.join("include/torch/csrc/api/include"))
        .flag(format!("-D_GLIBCXX_USE_CXX11_ABI={abi}"))
        .flag("-DGLOG_USE_GLOG_EXPORT")
        .flag_if_supported("-Wno-c++20-extensions")
        .flag_if_supported("-Wno-unused-parameter")
        .flag_if_supported("-Wno-deprecated-declarations")
        .warnings(false)
        .compile("ssp_shim");
}

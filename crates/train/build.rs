//! Build script: give this crate's binaries and test binaries an rpath to libtorch (exported by
//! `torch-sys` as `DEP_TCH_LIBTORCH_LIB`), so they run without `LD_LIBRARY_PATH`.
fn main() {
    if let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
    }
    println!("cargo:rerun-if-changed=build.rs");
}

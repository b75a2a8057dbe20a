//! Build script of the `ssp` binary: embed an rpath to libtorch (`torch-sys` exports its library
//! folder as `DEP_TCH_LIBTORCH_LIB` because this crate depends on it directly), so `ssp` runs
//! without `LD_LIBRARY_PATH`.
fn main() {
    if let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
    }
    println!("cargo:rerun-if-changed=build.rs");
}

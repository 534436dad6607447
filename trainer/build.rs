//! Link libtorch so that CUDA works and the binary finds it without environment.
//!
//! rustc links with --as-needed, which drops libtorch_cuda (nothing references it by symbol; it
//! registers the CUDA backend from static initialisers), so CUDA ops would fail at run time with
//! "Could not run 'aten::empty.memory_format' ... 'CUDA' backend". `-ltorch` under --no-as-needed keeps
//! it. The rpath lets the binary run here with no LD_LIBRARY_PATH; on the GPU machine LD_LIBRARY_PATH
//! points at that machine's torch/lib instead (same 2.11.0 build), which takes precedence over RUNPATH.
fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    if let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,--enable-new-dtags,-rpath,{lib}");
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
        println!("cargo:rustc-link-arg=-L{lib}");
        println!("cargo:rustc-link-arg=-ltorch");
        println!("cargo:rustc-link-arg=-Wl,--as-needed");
    }
}

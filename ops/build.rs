//! Builds csrc/autograd.cpp (a custom autograd function, which tch cannot define from Rust) against
//! the headers of the libtorch that torch-sys links.
fn main() {
    println!("cargo:rerun-if-changed=csrc/autograd.cpp");
    let lib = std::env::var("DEP_TCH_LIBTORCH_LIB").expect("torch-sys exports DEP_TCH_LIBTORCH_LIB");
    let root = std::path::Path::new(&lib).parent().expect("libtorch lib folder has a parent").to_path_buf();
    cc::Build::new()
        .cpp(true)
        .std("c++17")
        .define("_GLIBCXX_USE_CXX11_ABI", "1")
        .include(root.join("include"))
        .include(root.join("include/torch/csrc/api/include"))
        .flag_if_supported("-Wno-unused-parameter")
        .warnings(false)
        .file("csrc/autograd.cpp")
        .compile("ogd_autograd");
    println!("cargo:rustc-link-search=native={lib}");
    println!("cargo:rustc-link-lib=dylib=torch_cpu");
    println!("cargo:rustc-link-lib=dylib=c10");
}

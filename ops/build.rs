//! Builds the C++ shim against the headers of the libtorch that torch-sys links: csrc/autograd.cpp (a
//! custom autograd function, which tch cannot define from Rust; the allocator's counters) and
//! csrc/graph.cpp (CUDA graphs through libtorch's `at::cuda::CUDAGraph`). The graph shim also needs the
//! CUDA runtime headers of torch's wheel (nvidia/cu13/include plus the `nvidia-cuda-crt` wheel that
//! scripts/bootstrap.sh installs); without them it is left out and `ogd_ops::graph` says so at run time.
fn main() {
    println!("cargo:rerun-if-changed=csrc/autograd.cpp");
    println!("cargo:rerun-if-changed=csrc/graph.cpp");
    println!("cargo:rustc-check-cfg=cfg(ogd_cuda_graph)");
    let lib = std::env::var("DEP_TCH_LIBTORCH_LIB").expect("torch-sys exports DEP_TCH_LIBTORCH_LIB");
    let root = std::path::Path::new(&lib).parent().expect("libtorch lib folder has a parent").to_path_buf();
    // torch/lib -> torch -> site-packages -> nvidia/cu13/include (pip's CUDA headers).
    let cuda_include = root.parent().map(|sp| sp.join("nvidia/cu13/include"));
    if let Some(inc) = &cuda_include {
        // Installing the headers (scripts/bootstrap.sh) adds crt/ here: build the shim again then.
        println!("cargo:rerun-if-changed={}", inc.display());
    }
    let cuda_include = cuda_include.filter(|i| i.join("cuda_runtime_api.h").exists() && i.join("crt/host_config.h").exists());
    let mut build = cc::Build::new();
    build
        .cpp(true)
        .std("c++17")
        .define("_GLIBCXX_USE_CXX11_ABI", "1")
        .include(root.join("include"))
        .include(root.join("include/torch/csrc/api/include"))
        .flag_if_supported("-Wno-unused-parameter")
        .warnings(false)
        .file("csrc/autograd.cpp");
    match &cuda_include {
        Some(inc) => {
            build.include(inc).file("csrc/graph.cpp");
            println!("cargo:rustc-cfg=ogd_cuda_graph");
        }
        None => println!("cargo:warning=CUDA runtime headers not found next to {lib} (pip install nvidia-cuda-crt): CUDA graphs left out"),
    }
    build.compile("ogd_autograd");
    println!("cargo:rustc-link-search=native={lib}");
    println!("cargo:rustc-link-lib=dylib=torch_cpu");
    println!("cargo:rustc-link-lib=dylib=c10");
    if cuda_include.is_some() {
        println!("cargo:rustc-link-lib=dylib=torch_cuda");
        println!("cargo:rustc-link-lib=dylib=c10_cuda");
    }
}

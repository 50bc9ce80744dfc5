// Builds the OpenVDB shim (cpp/*.cpp) behind the cxx bridge in src/vdb/ffi.rs.
fn main() {
    let files = [
        "cpp/read.cpp",
        "cpp/write.cpp",
        "cpp/points.cpp",
        "cpp/isolated.cpp",
    ];
    cxx_build::bridge("src/vdb/ffi.rs")
        .files(files)
        .std("c++17")
        .flag_if_supported("-O2")
        .flag_if_supported("-Wno-deprecated-declarations")
        .flag_if_supported("-Wno-unused-parameter")
        .include("/usr/include")
        .compile("fireflakes_vdb");
    println!("cargo:rustc-link-lib=openvdb");
    println!("cargo:rustc-link-lib=tbb");
    println!("cargo:rustc-link-lib=Imath-3_1");
    // the direct decoder (cpp/read.cpp) calls blosc and zlib itself (OpenVDB links both)
    println!("cargo:rustc-link-lib=blosc");
    println!("cargo:rustc-link-lib=z");
    // and LZ4's block decoder (its own blosc chunk decoder): liblz4.so.1 is libblosc1's
    // dependency, so no -dev package is needed for it (the one function is declared in read.cpp)
    println!("cargo:rustc-link-lib=dylib:+verbatim=liblz4.so.1");
    for f in files.iter().chain(
        [
            "cpp/shim.h",
            "cpp/common.h",
            "cpp/points.h",
            "src/vdb/ffi.rs",
        ]
        .iter(),
    ) {
        println!("cargo:rerun-if-changed={f}");
    }
}

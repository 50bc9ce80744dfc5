// Bridge header seen by cxx: plain declarations only, no OpenVDB headers (they compile slowly and
// are kept in the .cpp files). Every function throws std::runtime_error on any failure; cxx turns
// that into Err on the Rust side. Messages start with a tag ("invalid: ", "notsupported: ",
// "missinggrid: ") that src/vdb/mod.rs maps onto the crate's error variants.
#pragma once
#include "rust/cxx.h"
#include <cstdint>
#include <memory>

namespace ffvdb {

struct GridInfoC;
struct MetaC;
struct MetaIn;
struct StatsC;
struct PointsC;
struct PointsIn;
struct ReadReqC;

// An open .vdb file (opaque to Rust); the OpenVDB state lives in Impl (common.h).
struct VdbFile {
    struct Impl;
    std::unique_ptr<Impl> impl;
    VdbFile();
    ~VdbFile();
};
// A set of grids being assembled for one write (opaque to Rust).
struct VdbWriter {
    struct Impl;
    std::unique_ptr<Impl> impl;
    VdbWriter();
    ~VdbWriter();
};

// read.cpp
std::unique_ptr<VdbFile> open_vdb(rust::Str path);
rust::Vec<GridInfoC> file_grids(VdbFile &f);
rust::Vec<MetaC> file_metadata(const VdbFile &f);
// Dense fill of one grid over `bbox` (see fill_grid in common.h for `vec3` / `axis`).
void read_grid_dense(VdbFile &f, rust::Str grid, rust::Slice<const int32_t> bbox, bool vec3,
                     int8_t axis, rust::Slice<float> x, rust::Slice<float> y, rust::Slice<float> z);
// Tests: read_grid_dense with the fill kernel chosen (common.h FillKernel: 0 auto, 1 the scalar
// loop, 2 AVX2), and whether this CPU can run the AVX2 one.
void read_grid_dense_kernel(VdbFile &f, rust::Str grid, rust::Slice<const int32_t> bbox, bool vec3,
                            int8_t axis, uint8_t kernel, rust::Slice<float> x, rust::Slice<float> y,
                            rust::Slice<float> z);
bool read_grid_dense_direct(rust::Str path, rust::Str grid, rust::Slice<const int32_t> bbox, bool vec3,
                            int8_t axis, uint8_t kernel, rust::Slice<float> x, rust::Slice<float> y,
                            rust::Slice<float> z);
void write_decoder_cases(rust::Str path, uint32_t compression, bool half);
bool fill_avx2_available();
rust::Vec<uint64_t> direct_blosc_counts(bool check);
int32_t blosc_chunk_decode(rust::Slice<const uint8_t> chunk, bool own, rust::Slice<uint8_t> out);
StatsC grid_stats(VdbFile &f, rust::Str grid);
double bench_bare_read(rust::Str path, rust::Str a, rust::Str b, rust::Str vel);
// Drop a file from the page cache (benches: a cold read).
void drop_page_cache(rust::Str path);

// isolated.cpp: the isolated reader process (see the file's header). Call only under the Rust
// side's reader mutex; `sandbox_start` only while holding the OpenVDB lock exclusively.
bool sandbox_running();
int32_t sandbox_pid();
void sandbox_start();
void sandbox_stop();
rust::Vec<GridInfoC> sandbox_open(rust::Str path, double timeout_s);
void sandbox_read(rust::Str path, rust::Slice<const ReadReqC> reqs, rust::Slice<const int32_t> bbox,
                  uint32_t threads, double timeout_s, rust::Slice<float> d0, rust::Slice<float> d1,
                  rust::Slice<float> d2, rust::Slice<float> d3, rust::Slice<float> d4,
                  rust::Slice<float> d5, rust::Slice<float> d6);
rust::Vec<StatsC> sandbox_stats(rust::Str path, double timeout_s);
void sandbox_validate(rust::Str path, double timeout_s);
void sandbox_test_fault(uint8_t kind, double timeout_s);

// write.cpp
std::unique_ptr<VdbWriter> new_writer();
void writer_add_float(VdbWriter &w, rust::Str name, rust::Slice<const int32_t> bbox,
                      rust::Slice<const float> values, rust::Str grid_class, bool half,
                      rust::Slice<const double> transform, float tolerance,
                      rust::Slice<const MetaIn> meta);
void writer_add_vec3(VdbWriter &w, rust::Str name, rust::Slice<const int32_t> bbox,
                     rust::Slice<const float> x, rust::Slice<const float> y,
                     rust::Slice<const float> z, rust::Str grid_class, rust::Str vector_type,
                     bool half, rust::Slice<const double> transform, float tolerance,
                     rust::Slice<const MetaIn> meta);
void writer_add_level_set(VdbWriter &w, rust::Str name, rust::Slice<const int32_t> bbox,
                          rust::Slice<const float> values, float half_width,
                          rust::Slice<const double> transform);
// The whole .vdb file, encoded onto `fd` (the caller's temporary file, from offset 0; the caller
// stamps the content UUID and commits it): its length; a failed write is "io: … [errno N]".
uint64_t writer_encode_fd(VdbWriter &w, rust::Str display_name, rust::Slice<const MetaIn> file_meta, int32_t fd);

// points.cpp
void writer_add_points(VdbWriter &w, rust::Str name, double voxel_size, const PointsIn &pts, bool reference);
PointsC read_points_grid(VdbFile &f, rust::Str grid);

} // namespace ffvdb

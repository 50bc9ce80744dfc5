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
void read_float_dense(VdbFile &f, rust::Str grid, rust::Slice<const int32_t> bbox,
                      rust::Slice<float> out);
void read_vec3_dense(VdbFile &f, rust::Str grid, rust::Slice<const int32_t> bbox,
                     rust::Slice<float> x, rust::Slice<float> y, rust::Slice<float> z);
void read_float_staggered(VdbFile &f, rust::Str grid, rust::Slice<const int32_t> bbox,
                          uint8_t axis, rust::Slice<float> out);
void read_vec3_staggered(VdbFile &f, rust::Str grid, rust::Slice<const int32_t> bbox,
                         rust::Slice<float> x, rust::Slice<float> y, rust::Slice<float> z);
StatsC grid_stats(VdbFile &f, rust::Str grid);
double bench_bare_read(rust::Str path, rust::Str a, rust::Str b, rust::Str vel);

// isolated.cpp
// Full read of every grid in a forked child: "" if fine, else the reason (error text, signal,
// timeout).
rust::String validate_isolated(rust::Str path, double timeout_s);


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
void writer_write(VdbWriter &w, rust::Str path, rust::Str display_name,
                  rust::Slice<const MetaIn> file_meta);

// points.cpp
void writer_add_points(VdbWriter &w, rust::Str name, double voxel_size, const PointsC &pts);
PointsC read_points_grid(VdbFile &f, rust::Str grid);

} // namespace ffvdb

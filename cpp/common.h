// Shared by the .cpp files (not seen by cxx): OpenVDB includes, the opaque types, helpers.
#pragma once
#include "fireflakes/src/vdb/ffi.rs.h"
#include <openvdb/openvdb.h>
#include <openvdb/io/File.h>
#include <cstdint>
#include <mutex>
#include <utility>
#include <stdexcept>
#include <string>
#include <vector>

namespace ffvdb {

struct VdbFile::Impl {
    std::string path;
    openvdb::io::File file;
    openvdb::GridPtrVecPtr meta; // metadata-only grids, read once at open
    explicit Impl(const std::string &p) : path(p), file(p) {}
};

struct VdbWriter::Impl {
    openvdb::GridPtrVec grids;
};

inline void init_once() {
    static std::once_flag flag;
    std::call_once(flag, [] { openvdb::initialize(); });
}

inline std::string s(rust::Str x) { return std::string(x.data(), x.size()); }

// Run f; turn any exception into std::runtime_error("<tag>: <where>: <what>").
template <typename F> auto guarded(const std::string &where, F &&f) -> decltype(f()) {
    try {
        return f();
    } catch (const std::runtime_error &e) {
        std::string m = e.what();
        // already tagged by us
        if (m.rfind("invalid: ", 0) == 0 || m.rfind("notsupported: ", 0) == 0 ||
            m.rfind("missinggrid: ", 0) == 0)
            throw;
        throw std::runtime_error("invalid: " + where + ": " + m);
    } catch (const std::bad_alloc &) {
        throw std::runtime_error("invalid: " + where +
                                 ": out of memory (corrupt size field or grid too large)");
    } catch (const std::exception &e) {
        throw std::runtime_error("invalid: " + where + ": " + e.what());
    } catch (...) {
        throw std::runtime_error("invalid: " + where + ": unknown C++ exception");
    }
}

// A box from 6 integers (min xyz, max xyz). Every extent must fit in an int32 (OpenVDB's
// CoordBBox::dim() computes max - min + 1 in int32).
inline openvdb::CoordBBox checked_box(const int32_t *b) {
    for (int a = 0; a < 3; ++a)
        if (int64_t(b[3 + a]) - int64_t(b[a]) + 1 > int64_t(INT32_MAX))
            throw std::runtime_error("notsupported: a box extent does not fit in 32 bits");
    return openvdb::CoordBBox(openvdb::Coord(b[0], b[1], b[2]), openvdb::Coord(b[3], b[4], b[5]));
}

inline openvdb::CoordBBox to_bbox(rust::Slice<const int32_t> b) {
    if (b.size() != 6) throw std::runtime_error("invalid: bbox needs 6 integers");
    return checked_box(b.data());
}

// Voxels in a box (0 when empty); throws when the count does not fit in size_t.
inline size_t bbox_len(const openvdb::CoordBBox &b) {
    uint64_t n = 1;
    for (int a = 0; a < 3; ++a) {
        int64_t d = int64_t(b.max()[a]) - int64_t(b.min()[a]) + 1;
        if (d <= 0) return 0;
        if (__builtin_mul_overflow(n, uint64_t(d), &n))
            throw std::runtime_error("notsupported: a box of more than 2^64 voxels");
    }
    return size_t(n);
}

// Find a grid by name among the metadata-only grids, or throw "missinggrid".
inline openvdb::GridBase::ConstPtr find_meta(const VdbFile::Impl &f, const std::string &name) {
    for (auto &g : *f.meta)
        if (g->getName() == name) return g;
    throw std::runtime_error("missinggrid: " + f.path + ": no grid named '" + name + "'");
}

// Column-vector 4x4 (row-major, world = M * [i j k 1]^T) -> OpenVDB transform.
inline openvdb::math::Transform::Ptr to_transform(rust::Slice<const double> m) {
    if (m.size() != 16) throw std::runtime_error("invalid: transform needs 16 numbers");
    openvdb::Mat4d mat; // OpenVDB: row vectors, world = [i j k 1] * mat
    for (int r = 0; r < 4; ++r)
        for (int c = 0; c < 4; ++c) mat(c, r) = m[r * 4 + c];
    return openvdb::math::Transform::createLinearTransform(mat);
}

// ---- shared by the in-process reader (read.cpp) and the isolated reader process (isolated.cpp)

// One grid's description from the file's metadata (plain C++: the isolated reader serializes it,
// the parent turns it into GridInfoC).
struct GridMeta {
    std::string name, value_type, grid_class, vector_type;
    double voxel_size[3] = {0, 0, 0};
    double transform[16] = {}; // row-major, column-vector convention
    bool linear = false;
    uint64_t active_voxels = 0;
    bool has_bbox = false;
    int32_t bbox[6] = {0, 0, 0, 0, 0, 0};
    bool saved_as_half = false;
    int64_t point_count = -1;
    std::vector<std::pair<std::string, std::string>> meta;
};

// The grids of an open file (metadata; the tree too for old files without the file_* statistics
// and for point grids).
std::vector<GridMeta> grid_metas(openvdb::io::File &file, const openvdb::GridPtrVec &meta,
                                 const std::string &path);

rust::Vec<GridInfoC> grid_infos(const std::vector<GridMeta> &metas);

// How the dense fill spreads its leaf blocks: TBB (in-process) or `threads` plain threads (the
// isolated reader, a forked process whose TBB has no workers).
struct Par {
    bool tbb;
    int threads;
};

// Which copy of leaf blocks fill_grid uses for float and vec3s grids: Auto = the AVX2 block
// kernels when the CPU has AVX2, else the voxel-at-a-time loop; Scalar = always that loop; Avx2 =
// the kernels or a "notsupported" error. Both give the same bits; only the tests (through
// read_grid_dense_kernel) pick one.
enum class FillKernel : uint8_t { Auto = 0, Scalar = 1, Avx2 = 2 };

// Fill the dense box `bb` (x fastest) from grid `g`. Scalar grids (float/double): out[0];
// `axis` −1, or 0..2 for a grid staggered along that axis. Vec3 grids (vec3s/vec3d): out[0..2]
// (SoA); `axis` −1, or 3 for a staggered grid (each component averaged along its own axis).
// Every voxel of the box is written exactly once.
void fill_grid(const openvdb::GridBase &g, const openvdb::CoordBBox &bb, bool vec3, int axis,
               float *const out[3], Par par, const std::string &path,
               FillKernel kernel = FillKernel::Auto);

// A read-only private mapping of a whole file (the isolated reader keeps the open file's).
struct FileMap {
    const uint8_t *at = nullptr;
    size_t len = 0;
    FileMap() = default;
    FileMap(const FileMap &) = delete;
    FileMap &operator=(const FileMap &) = delete;
    ~FileMap();
    bool map(const std::string &path); // false: cannot be mapped (empty, refused)
    void reset();

  private:
    void populate(); // the pages in one call for a VDB file of at most 256 MiB (read.cpp)
};

// The direct decoder (read.cpp): grid `g` of the mapped `file` into the box, or false when it is
// not a grid it reads (OpenVDB's fill_grid then); throws when the grid does not decode.
bool direct_fill(const uint8_t *file, size_t len, const GridPlanC &g, const openvdb::CoordBBox &bb,
                 bool vec3, int axis, float *const out[3], FillKernel kernel = FillKernel::Auto);
// The plan of the one grid named `name`, or null (none, or several of that name).
const GridPlanC *unique_plan(const rust::Vec<GridPlanC> &plans, const std::string &name);

struct GridStatsPlain {
    uint64_t value_count = 0, nonfinite = 0;
    std::vector<double> min, max;
};
GridStatsPlain stats_of(const openvdb::GridBase &g);
StatsC to_stats(const GridStatsPlain &p);

} // namespace ffvdb

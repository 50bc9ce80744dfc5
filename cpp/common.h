// Shared by the .cpp files (not seen by cxx): OpenVDB includes, the opaque types, helpers.
#pragma once
#include "fireflakes/src/vdb/ffi.rs.h"
#include <openvdb/openvdb.h>
#include <openvdb/io/File.h>
#include <mutex>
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

inline openvdb::CoordBBox to_bbox(rust::Slice<const int32_t> b) {
    if (b.size() != 6) throw std::runtime_error("invalid: bbox needs 6 integers");
    return openvdb::CoordBBox(openvdb::Coord(b[0], b[1], b[2]), openvdb::Coord(b[3], b[4], b[5]));
}

inline size_t bbox_len(const openvdb::CoordBBox &b) {
    auto d = b.dim();
    return size_t(d.x()) * size_t(d.y()) * size_t(d.z());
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

} // namespace ffvdb

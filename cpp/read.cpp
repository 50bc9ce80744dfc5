// Reading: open, list grids (metadata only), dense reads of float / vec3 grids, statistics, and
// the bare-OpenVDB reference read used by benches/vdb_read.rs.
#include "common.h"
#include <openvdb/points/PointCount.h>
#include <openvdb/points/PointDataGrid.h>
#include <openvdb/tools/Dense.h>
#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>
#include <algorithm>
#include <cmath>
#include <atomic>
#include <limits>
#include <system_error>
#include <thread>
#include <cstring>
#include <fcntl.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>
#include <blosc.h>
#include <zlib.h>
#if defined(__x86_64__)
#include <immintrin.h>
#endif

namespace ffvdb {

using namespace openvdb;

VdbFile::VdbFile() = default;
VdbFile::~VdbFile() = default;

std::unique_ptr<VdbFile> open_vdb(rust::Str path_) {
    std::string path = s(path_);
    return guarded(path, [&] {
        init_once();
        auto f = std::make_unique<VdbFile>();
        f->impl = std::make_unique<VdbFile::Impl>(path);
        // open(false): no delayed loading / memory mapping. The default path segfaulted on
        // corrupt files; this one reads everything eagerly and throws.
        f->impl->file.open(false);
        f->impl->meta = f->impl->file.readAllGridMetadata();
        return f;
    });
}

static std::string value_type_of(const GridBase &g) {
    if (g.isType<points::PointDataGrid>()) return "points";
    return g.valueType();
}

std::vector<GridMeta> grid_metas(io::File &file, const GridPtrVec &meta, const std::string &path) {
    std::vector<GridMeta> out;
    for (auto &g : meta) {
        GridMeta gi;
        const std::string where = path + ": grid '" + g->getName() + "'";
        gi.name = g->getName();
        gi.value_type = value_type_of(*g);
        gi.grid_class = GridBase::gridClassToString(g->getGridClass());
        gi.vector_type = GridBase::vecTypeToString(g->getVectorType());
        Vec3d vs = g->transform().voxelSize();
        for (int a = 0; a < 3; ++a) gi.voxel_size[a] = vs[a];
        auto map = g->transform().baseMap();
        gi.linear = map->isLinear();
        Mat4d m = gi.linear ? map->getAffineMap()->getMat4() : Mat4d::identity();
        for (int r = 0; r < 4; ++r)
            for (int c = 0; c < 4; ++c) gi.transform[r * 4 + c] = m(c, r);
        gi.saved_as_half = g->saveFloatAsHalf();

        bool have_count = false, have_bbox = false;
        if (auto c = g->getMetadata<Int64Metadata>(GridBase::META_FILE_VOXEL_COUNT)) {
            if (c->value() < 0) throw std::runtime_error("invalid: " + where + ": negative voxel count");
            gi.active_voxels = uint64_t(c->value());
            have_count = true;
        }
        auto bmin = g->getMetadata<Vec3IMetadata>(GridBase::META_FILE_BBOX_MIN);
        auto bmax = g->getMetadata<Vec3IMetadata>(GridBase::META_FILE_BBOX_MAX);
        if (bmin && bmax) {
            have_bbox = true;
            Vec3i a = bmin->value(), b = bmax->value();
            if (have_count && gi.active_voxels > 0) {
                // a box with its minimum above its maximum is no box (OpenVDB writes that only
                // for an empty grid); the header pass compares these with the tree for the tree
                // types it walks, this catches the others
                for (int k = 0; k < 3; ++k)
                    if (a[k] > b[k])
                        throw std::runtime_error("invalid: " + where + ": its file_bbox_min " + std::to_string(a[k]) +
                                                 " is above its file_bbox_max " + std::to_string(b[k]) + " on axis " +
                                                 "xyz"[k] + " for " + std::to_string(gi.active_voxels) +
                                                 " active voxels (corrupt statistics metadata)");
                gi.has_bbox = true;
                for (int k = 0; k < 3; ++k) {
                    gi.bbox[k] = a[k];
                    gi.bbox[3 + k] = b[k];
                }
            }
        }
        bool is_points = g->isType<points::PointDataGrid>();
        if (!have_count || !have_bbox || is_points) {
            // Older files lack the file_* statistics; points need the tree for the count.
            GridBase::Ptr full = file.readGrid(g->getName());
            gi.active_voxels = full->activeVoxelCount();
            gi.has_bbox = false;
            if (gi.active_voxels > 0) {
                CoordBBox bb = full->evalActiveVoxelBoundingBox();
                gi.has_bbox = true;
                for (int k = 0; k < 3; ++k) {
                    gi.bbox[k] = bb.min()[k];
                    gi.bbox[3 + k] = bb.max()[k];
                }
            }
            if (is_points) {
                auto pg = gridPtrCast<points::PointDataGrid>(full);
                gi.point_count = int64_t(points::pointCount(pg->constTree()));
            }
        }
        for (auto it = g->beginMeta(); it != g->endMeta(); ++it)
            gi.meta.emplace_back(it->first, it->second ? it->second->str() : "");
        out.push_back(std::move(gi));
    }
    return out;
}

static GridInfoC to_info(const GridMeta &g) {
    GridInfoC gi;
    gi.name = rust::String(g.name);
    gi.value_type = rust::String(g.value_type);
    gi.grid_class = rust::String(g.grid_class);
    gi.vector_type = rust::String(g.vector_type);
    for (double v : g.voxel_size) gi.voxel_size.push_back(v);
    for (double v : g.transform) gi.transform.push_back(v);
    gi.linear = g.linear;
    gi.active_voxels = g.active_voxels;
    if (g.has_bbox)
        for (int32_t v : g.bbox) gi.bbox.push_back(v);
    gi.saved_as_half = g.saved_as_half;
    gi.point_count = g.point_count;
    for (auto &kv : g.meta) {
        gi.meta_keys.push_back(rust::String(kv.first));
        gi.meta_vals.push_back(rust::String(kv.second));
    }
    return gi;
}

rust::Vec<GridInfoC> grid_infos(const std::vector<GridMeta> &metas) {
    rust::Vec<GridInfoC> out;
    for (auto &g : metas) out.push_back(to_info(g));
    return out;
}

rust::Vec<GridInfoC> file_grids(VdbFile &vf) {
    auto &f = *vf.impl;
    return guarded(f.path, [&] { return grid_infos(grid_metas(f.file, *f.meta, f.path)); });
}

rust::Vec<MetaC> file_metadata(const VdbFile &vf) {
    rust::Vec<MetaC> out;
    try {
        auto m = vf.impl->file.getMetadata();
        for (auto it = m->beginMeta(); it != m->endMeta(); ++it) {
            MetaC c;
            c.key = rust::String(it->first);
            c.value = rust::String(it->second ? it->second->str() : "");
            out.push_back(std::move(c));
        }
    } catch (...) {
    }
    return out;
}

static GridBase::Ptr read_grid(VdbFile::Impl &f, const std::string &name) {
    find_meta(f, name); // typed "missinggrid" error first
    return f.file.readGrid(name);
}

template <typename GridT, typename OutT>
static void dense_into(const GridT &g, const CoordBBox &bb, OutT *out) {
    tools::Dense<OutT, tools::LayoutXYZ> dense(bb, out);
    tools::copyToDense(g, dense);
}

// Run f(begin, end) over [0, n) in chunks: TBB, or `threads` plain threads taking chunks from a
// shared counter (the isolated reader). The chunks write disjoint outputs, so the result does not
// depend on the split.
template <typename F> static void par_blocks(size_t n, Par par, const F &f) {
    if (par.tbb) {
        tbb::parallel_for(tbb::blocked_range<size_t>(0, n),
                          [&](const tbb::blocked_range<size_t> &r) { f(r.begin(), r.end()); });
        return;
    }
    const size_t t = std::min<size_t>(size_t(std::max(par.threads, 1)), std::max<size_t>(n / 16, 1));
    if (t <= 1) {
        f(0, n);
        return;
    }
    const size_t chunk = std::max<size_t>(n / (t * 8), 1);
    std::atomic<size_t> next{0};
    auto work = [&] {
        for (;;) {
            size_t b = next.fetch_add(chunk);
            if (b >= n) return;
            f(b, std::min(n, b + chunk));
        }
    };
    std::vector<std::thread> pool;
    for (size_t i = 1; i < t; ++i) {
        try {
            pool.emplace_back(work);
        } catch (const std::system_error &) {
            break; // fewer threads: the calling thread takes the rest
        }
    }
    work();
    for (auto &th : pool) th.join();
}

// One leaf-aligned block of D^3 voxels at origin `o`, its part inside `bb`: from a leaf buffer
// `buf` (z fastest, index x << 2L | y << L | z), or the tile / background value `v` when `buf` is
// null. `block` (the AVX2 kernels) may copy it and return true; else the voxel-at-a-time loop.
template <int D, typename V, typename Store, typename Block>
static inline void copy_block(const V *buf, const V &v, const Coord &o, const CoordBBox &bb,
                              const Store &store, const Block &block) {
    constexpr int L = D == 8 ? 3 : D == 16 ? 4 : D == 32 ? 5 : -1;
    static_assert(L > 0, "block size");
    const Coord lo = bb.min(), hi = bb.max();
    const size_t nx = size_t(bb.dim().x()), slab = nx * size_t(bb.dim().y());
    const int x0 = std::max(o.x(), lo.x()), x1 = std::min(o.x() + D - 1, hi.x());
    const int y0 = std::max(o.y(), lo.y()), y1 = std::min(o.y() + D - 1, hi.y());
    const int z0 = std::max(o.z(), lo.z()), z1 = std::min(o.z() + D - 1, hi.z());
    if (block(buf, v, o, x0, x1, y0, y1, z0, z1)) return;
    for (int z = z0; z <= z1; ++z)
        for (int y = y0; y <= y1; ++y) {
            size_t n = size_t(x0 - lo.x()) + nx * size_t(y - lo.y()) + slab * size_t(z - lo.z());
            if (buf) {
                const int s = ((y & (D - 1)) << L) | (z & (D - 1));
                for (int x = x0; x <= x1; ++x, ++n) store(n, buf[((x & (D - 1)) << 2 * L) | s]);
            } else {
                for (int x = x0; x <= x1; ++x, ++n) store(n, v);
            }
        }
}

// Write every voxel of `bb` exactly once, x fastest: `store(n, v)` gets the linear index in the
// box and the tree's value there (the same values as tools::copyToDense: leaves are copied,
// active or not; a leaf-sized block with no leaf takes the tile / background value there). The box
// is cut into leaf-aligned 8^3 blocks processed in parallel (each block writes disjoint outputs,
// so the result does not depend on the split). No staging buffer and no pre-fill of the output.
// `block(leaf_buffer_or_null, tile_value, o, x0, x1, y0, y1, z0, z1)` may copy a whole block (its
// part inside the box) itself and return true (the AVX2 kernels below); when it returns false the
// block takes the voxel-at-a-time loop.
template <typename TreeT, typename Store, typename Block>
static void fill_box(const TreeT &tree, const CoordBBox &bb, const Store &store, Par par,
                     const Block &block) {
    using LeafT = typename TreeT::LeafNodeType;
    using V = typename TreeT::ValueType;
    constexpr int D = int(LeafT::DIM);
    const Coord lo = bb.min(), hi = bb.max();
    const Coord b0(lo.x() & ~(D - 1), lo.y() & ~(D - 1), lo.z() & ~(D - 1));
    const size_t bx = size_t((hi.x() - b0.x()) / D) + 1, by = size_t((hi.y() - b0.y()) / D) + 1,
                 bz = size_t((hi.z() - b0.z()) / D) + 1;
    auto origin = [&](size_t b) {
        return Coord(b0.x() + int(b % bx) * D, b0.y() + int((b / bx) % by) * D,
                     b0.z() + int(b / (bx * by)) * D);
    };
    par_blocks(bx * by * bz, par, [&](size_t b_begin, size_t b_end) {
        tree::ValueAccessor<const TreeT> acc(tree);
        // The trees are decoded whole before the fill, so a leaf buffer is rarely still in the
        // cache: the next block's leaf is looked up one block ahead and its buffer prefetched
        // while this block is copied (the copy is otherwise bound by those loads).
        const LeafT *next = b_begin < b_end ? acc.probeConstLeaf(origin(b_begin)) : nullptr;
        for (size_t b = b_begin; b < b_end; ++b) {
            const Coord o = origin(b);
            const LeafT *leaf = next;
            next = b + 1 < b_end ? acc.probeConstLeaf(origin(b + 1)) : nullptr;
            if (next) {
                const char *p = reinterpret_cast<const char *>(next->buffer().data());
                for (size_t i = 0; i < sizeof(V) * LeafT::SIZE; i += 64) __builtin_prefetch(p + i);
            }
            if (leaf)
                copy_block<D>(leaf->buffer().data(), V(), o, bb, store, block);
            else
                copy_block<D>(static_cast<const V *>(nullptr), acc.getValue(o), o, bb, store, block);
        }
    });
}

// No block kernel: every block takes fill_box's voxel-at-a-time loop.
struct NoBlockKernel {
    template <typename... A> bool operator()(const A &...) const { return false; }
};

// ---- AVX2 block kernels for float and Vec3f leaves (x86-64; chosen at run time, see fill_grid)
//
// A leaf buffer is z fastest (index x << 6 | y << 3 | z) and the box x fastest, so for each y of a
// block the 8x8 (x, z) plane is a transpose: load the 8 z-rows (one per x) of the plane, transpose
// them in registers (unpack / shuffle / 128-bit lane permutes), store each of the 8 resulting
// x-rows (one per z) as 8 contiguous floats of the output. A Vec3f row of 8 voxels is 3 loads of
// 8 floats (x y z interleaved); each component is gathered from them with two blends and one
// lane-crossing permute (vpermps) before its transpose, so the three SoA outputs are written
// straight from registers. Only loads, shuffles, blends, permutes and stores: no arithmetic, so
// every bit (NaN payloads, -0, denormals) is the scalar loop's. Rows of a block cut by the box in
// x go through a small stack row; rows cut in z or y are skipped. A block without a leaf (tile or
// background) stores the broadcast value.
#if defined(__x86_64__)
#define FF_AVX2 __attribute__((target("avx2")))
#define FF_AVX2_INLINE __attribute__((target("avx2"), always_inline))

FF_AVX2_INLINE static inline void transpose8(__m256 r[8]) {
    const __m256 t0 = _mm256_unpacklo_ps(r[0], r[1]), t1 = _mm256_unpackhi_ps(r[0], r[1]);
    const __m256 t2 = _mm256_unpacklo_ps(r[2], r[3]), t3 = _mm256_unpackhi_ps(r[2], r[3]);
    const __m256 t4 = _mm256_unpacklo_ps(r[4], r[5]), t5 = _mm256_unpackhi_ps(r[4], r[5]);
    const __m256 t6 = _mm256_unpacklo_ps(r[6], r[7]), t7 = _mm256_unpackhi_ps(r[6], r[7]);
    const __m256 s0 = _mm256_shuffle_ps(t0, t2, _MM_SHUFFLE(1, 0, 1, 0));
    const __m256 s1 = _mm256_shuffle_ps(t0, t2, _MM_SHUFFLE(3, 2, 3, 2));
    const __m256 s2 = _mm256_shuffle_ps(t1, t3, _MM_SHUFFLE(1, 0, 1, 0));
    const __m256 s3 = _mm256_shuffle_ps(t1, t3, _MM_SHUFFLE(3, 2, 3, 2));
    const __m256 s4 = _mm256_shuffle_ps(t4, t6, _MM_SHUFFLE(1, 0, 1, 0));
    const __m256 s5 = _mm256_shuffle_ps(t4, t6, _MM_SHUFFLE(3, 2, 3, 2));
    const __m256 s6 = _mm256_shuffle_ps(t5, t7, _MM_SHUFFLE(1, 0, 1, 0));
    const __m256 s7 = _mm256_shuffle_ps(t5, t7, _MM_SHUFFLE(3, 2, 3, 2));
    r[0] = _mm256_permute2f128_ps(s0, s4, 0x20);
    r[1] = _mm256_permute2f128_ps(s1, s5, 0x20);
    r[2] = _mm256_permute2f128_ps(s2, s6, 0x20);
    r[3] = _mm256_permute2f128_ps(s3, s7, 0x20);
    r[4] = _mm256_permute2f128_ps(s0, s4, 0x31);
    r[5] = _mm256_permute2f128_ps(s1, s5, 0x31);
    r[6] = _mm256_permute2f128_ps(s2, s6, 0x31);
    r[7] = _mm256_permute2f128_ps(s3, s7, 0x31);
}

// The box part of one block, as fill_box's loops see it.
struct BlockPart {
    int ox, x0, x1, y0, y1, oz, z0, z1;
    Coord lo;
    size_t nx, slab;
    __attribute__((always_inline)) size_t at(int y, int z) const { // output index of (x0, y, z)
        return size_t(x0 - lo.x()) + nx * size_t(y - lo.y()) + slab * size_t(z - lo.z());
    }
};

// Store the 8 x-rows r[z - oz] of plane y (x lanes ox..ox+7) for z0..z1, lanes x0..x1 only.
FF_AVX2_INLINE static inline void store_rows(const BlockPart &p, int y, const __m256 r[8], float *out) {
    if (p.x0 == p.ox && p.x1 == p.ox + 7) {
        if (p.z0 == p.oz && p.z1 == p.oz + 7) {
            float *dst = out + p.at(y, p.z0);
#pragma GCC unroll 8
            for (int k = 0; k < 8; ++k) _mm256_storeu_ps(dst + p.slab * size_t(k), r[k]);
        } else {
            for (int z = p.z0; z <= p.z1; ++z) _mm256_storeu_ps(out + p.at(y, z), r[z - p.oz]);
        }
    } else {
        alignas(32) float row[8];
        const size_t bytes = size_t(p.x1 - p.x0 + 1) * sizeof(float);
        for (int z = p.z0; z <= p.z1; ++z) {
            _mm256_store_ps(row, r[z - p.oz]);
            std::memcpy(out + p.at(y, z), row + (p.x0 - p.ox), bytes);
        }
    }
}

// Prefetch the output lines of plane y (the first and last float of each row z0..z1): the
// stores of a block hit lines no cache holds (the x-neighbour block shares only some of them).
FF_AVX2_INLINE static inline void prefetch_rows(const BlockPart &p, int y, float *out) {
    if (y > p.y1) return;
    const int last = p.x1 - p.x0;
    for (int z = p.z0; z <= p.z1; ++z) {
        float *row = out + p.at(y, z);
        __builtin_prefetch(row, 1);
        __builtin_prefetch(row + last, 1);
    }
}

FF_AVX2_INLINE static inline void store_const(const BlockPart &p, float v, float *out) {
    __m256 r[8];
    for (int i = 0; i < 8; ++i) r[i] = _mm256_set1_ps(v);
    for (int y = p.y0; y <= p.y1; ++y) store_rows(p, y, r, out);
}

// One block of a float leaf (buf: its 512 values) or tile (buf null, value v).
FF_AVX2 static void block_f32_avx2(const BlockPart &p, const float *buf, float v, float *out) {
    if (!buf) return store_const(p, v, out);
    prefetch_rows(p, p.y0, out);
    for (int y = p.y0; y <= p.y1; ++y) {
        prefetch_rows(p, y + 1, out);
        const float *plane = buf + ((y & 7) << 3);
        __m256 r[8];
        for (int x = 0; x < 8; ++x) r[x] = _mm256_loadu_ps(plane + (x << 6));
        transpose8(r);
        store_rows(p, y, r, out);
    }
}

// Component C of the 8 voxels of a Vec3f row (x0 y0 z0 x1 y1 z1 x2 y2 | z2 x3 ... | ... z7):
// component C of voxel k is float 3k + C, i.e. lane (3k + C) % 8 of load (3k + C) / 8; those lanes
// of the three loads are disjoint, so two blends put all 8 in one register (voxel k in lane
// (3k + C) % 8) and vpermps moves voxel k to lane k.
template <int C> FF_AVX2_INLINE static inline __m256 vec3_component(const float *row) {
    constexpr int m1 = C == 0 ? 0x92 : C == 1 ? 0x24 : 0x49; // lanes taken from the 2nd load
    constexpr int m2 = C == 0 ? 0x24 : C == 1 ? 0x49 : 0x92; // lanes taken from the 3rd load
    const __m256i perm = C == 0   ? _mm256_setr_epi32(0, 3, 6, 1, 4, 7, 2, 5)
                         : C == 1 ? _mm256_setr_epi32(1, 4, 7, 2, 5, 0, 3, 6)
                                  : _mm256_setr_epi32(2, 5, 0, 3, 6, 1, 4, 7);
    const __m256 t = _mm256_blend_ps(_mm256_blend_ps(_mm256_loadu_ps(row), _mm256_loadu_ps(row + 8), m1),
                                     _mm256_loadu_ps(row + 16), m2);
    return _mm256_permutevar8x32_ps(t, perm);
}

template <int C> FF_AVX2_INLINE static inline void vec3_plane(const BlockPart &p, int y, const float *plane,
                                                      float *out) {
    __m256 r[8];
    for (int x = 0; x < 8; ++x) r[x] = vec3_component<C>(plane + 3 * (x << 6));
    transpose8(r);
    store_rows(p, y, r, out);
}

// One block of a Vec3f leaf (buf: its 512 x 3 interleaved floats) or tile (buf null, value v).
FF_AVX2 static void block_v3_avx2(const BlockPart &p, const float *buf, const float v[3],
                                  float *const out[3]) {
    if (!buf) {
        for (int c = 0; c < 3; ++c) store_const(p, v[c], out[c]);
        return;
    }
    for (int c = 0; c < 3; ++c) prefetch_rows(p, p.y0, out[c]);
    for (int y = p.y0; y <= p.y1; ++y) {
        for (int c = 0; c < 3; ++c) prefetch_rows(p, y + 1, out[c]);
        const float *plane = buf + 3 * ((y & 7) << 3);
        vec3_plane<0>(p, y, plane, out[0]);
        vec3_plane<1>(p, y, plane, out[1]);
        vec3_plane<2>(p, y, plane, out[2]);
    }
}
#undef FF_AVX2
#undef FF_AVX2_INLINE
#endif

static bool cpu_has_avx2() {
#if defined(__x86_64__)
    static const bool yes = __builtin_cpu_supports("avx2");
    return yes;
#else
    return false;
#endif
}

bool fill_avx2_available() { return cpu_has_avx2(); }

// The block kernel fill_grid passes to fill_box for float and Vec3f trees (AVX2), or none.
struct Avx2Blocks {
    CoordBBox bb;
    float *const *out;
    BlockPart part(const Coord &o, int x0, int x1, int y0, int y1, int z0, int z1) const {
        const size_t nx = size_t(bb.dim().x());
        return BlockPart{o.x(), x0, x1, y0, y1, o.z(), z0, z1, bb.min(), nx, nx * size_t(bb.dim().y())};
    }
    bool operator()(const float *buf, float v, const Coord &o, int x0, int x1, int y0, int y1, int z0,
                    int z1) const {
#if defined(__x86_64__)
        block_f32_avx2(part(o, x0, x1, y0, y1, z0, z1), buf, v, out[0]);
        return true;
#else
        return false;
#endif
    }
    bool operator()(const Vec3f *buf, const Vec3f &v, const Coord &o, int x0, int x1, int y0, int y1,
                    int z0, int z1) const {
#if defined(__x86_64__)
        static_assert(sizeof(Vec3f) == 3 * sizeof(float), "Vec3f is three packed floats");
        const float tile[3] = {v[0], v[1], v[2]};
        block_v3_avx2(part(o, x0, x1, y0, y1, z0, z1), reinterpret_cast<const float *>(buf), tile,
                      out);
        return true;
#else
        return false;
#endif
    }
};

// Staggered (MAC) variant of fill_box: for every cell c of `bb`, `store(n, v, nb)` gets the value
// at c and nb[a] = the value at c + e_a (a = 0, 1, 2), so the caller averages faces to centres in
// the same pass. Neighbours inside the block come from the leaf buffer; across the + faces of the
// block from the neighbouring leaf, or its tile / background value when there is no leaf there.
template <typename TreeT, typename Store>
static void fill_box_staggered(const TreeT &tree, const CoordBBox &bb, const Store &store,
                               Par par) {
    using LeafT = typename TreeT::LeafNodeType;
    using V = typename TreeT::ValueType;
    constexpr int D = int(LeafT::DIM);
    constexpr int L = int(LeafT::LOG2DIM);
    const Coord lo = bb.min(), hi = bb.max();
    const Coord b0(lo.x() & ~(D - 1), lo.y() & ~(D - 1), lo.z() & ~(D - 1));
    const size_t bx = size_t((hi.x() - b0.x()) / D) + 1, by = size_t((hi.y() - b0.y()) / D) + 1,
                 bz = size_t((hi.z() - b0.z()) / D) + 1;
    const size_t nx = size_t(bb.dim().x()), slab = nx * size_t(bb.dim().y());
    const int step[3] = {1 << 2 * L, 1 << L, 1}; // buffer offset of +x, +y, +z
    par_blocks(bx * by * bz, par, [&](size_t b_begin, size_t b_end) {
        tree::ValueAccessor<const TreeT> acc(tree);
        for (size_t b = b_begin; b < b_end; ++b) {
            const Coord o(b0.x() + int(b % bx) * D, b0.y() + int((b / bx) % by) * D,
                          b0.z() + int(b / (bx * by)) * D);
            const int x0 = std::max(o.x(), lo.x()), x1 = std::min(o.x() + D - 1, hi.x());
            const int y0 = std::max(o.y(), lo.y()), y1 = std::min(o.y() + D - 1, hi.y());
            const int z0 = std::max(o.z(), lo.z()), z1 = std::min(o.z() + D - 1, hi.z());
            const LeafT *leaf = acc.probeConstLeaf(o);
            const V *buf = leaf ? leaf->buffer().data() : nullptr;
            const V here = leaf ? V() : acc.getValue(o);
            // the + neighbour blocks
            const V *nbuf[3];
            V ntile[3];
            for (int a = 0; a < 3; ++a) {
                Coord on = o;
                on[a] += D;
                const LeafT *nl = acc.probeConstLeaf(on);
                nbuf[a] = nl ? nl->buffer().data() : nullptr;
                ntile[a] = nl ? V() : acc.getValue(on);
            }
            for (int z = z0; z <= z1; ++z)
                for (int y = y0; y <= y1; ++y) {
                    size_t n = size_t(x0 - lo.x()) + nx * size_t(y - lo.y()) +
                               slab * size_t(z - lo.z());
                    for (int x = x0; x <= x1; ++x, ++n) {
                        const int l[3] = {x & (D - 1), y & (D - 1), z & (D - 1)};
                        const int i = (l[0] << 2 * L) | (l[1] << L) | l[2];
                        V nb[3];
                        for (int a = 0; a < 3; ++a) {
                            if (l[a] < D - 1)
                                nb[a] = buf ? buf[i + step[a]] : here;
                            else // wraps to local 0 along a in the + neighbour block
                                nb[a] = nbuf[a] ? nbuf[a][i - (D - 1) * step[a]] : ntile[a];
                        }
                        store(n, buf ? buf[i] : here, nb);
                    }
                }
        }
    });
}

static std::runtime_error wrong_type(const std::string &path, const GridBase &g, const char *want) {
    return std::runtime_error("notsupported: " + path + ": grid '" + g.getName() + "' has value type " +
                              value_type_of(g) + ", expected " + want);
}

template <typename GridT> static const GridT *as(const GridBase &g) {
    return g.isType<GridT>() ? static_cast<const GridT *>(&g) : nullptr;
}

// Whether a fill takes the AVX2 block kernels for `kernel` (Avx2 on a CPU without: an error).
static bool use_avx2(FillKernel kernel) {
    if (kernel == FillKernel::Avx2 && !cpu_has_avx2())
        throw std::runtime_error("notsupported: the AVX2 fill kernel needs a CPU with AVX2");
    return kernel != FillKernel::Scalar && cpu_has_avx2();
}

// The store of a vec3 fill: each value split into the three SoA outputs.
struct SplitStore {
    float *p[3];
    void operator()(size_t i, const Vec3f &v) const {
        p[0][i] = v[0];
        p[1][i] = v[1];
        p[2][i] = v[2];
    }
};

void fill_grid(const GridBase &g, const CoordBBox &bb, bool vec3, int axis, float *const out[3],
               Par par, const std::string &path, FillKernel kernel) {
    // the AVX2 block kernels (same bits as the voxel loop) for float and vec3s trees, when the CPU
    // has AVX2 and the caller did not ask for the scalar loop (tests compare the two)
    const bool avx2 = use_avx2(kernel);
    const Avx2Blocks blocks{bb, out};
    if (!vec3) {
        if (axis < -1 || axis > 2) throw std::runtime_error("invalid: staggered axis out of range");
        float *o = out[0];
        const int a = axis;
        if (auto fg = as<FloatGrid>(g)) {
            auto store = [o](size_t n, float v) { o[n] = v; };
            if (a < 0 && avx2)
                fill_box(fg->constTree(), bb, store, par, blocks);
            else if (a < 0)
                fill_box(fg->constTree(), bb, store, par, NoBlockKernel());
            else // out(c) = 0.5 (U(c) + U(c + e_axis)) (module docs of src/vdb/mod.rs)
                fill_box_staggered(fg->constTree(), bb,
                                   [o, a](size_t n, float v, const float *nb) { o[n] = 0.5f * (v + nb[a]); },
                                   par);
        } else if (auto dg = as<DoubleGrid>(g)) {
            if (a < 0)
                fill_box(dg->constTree(), bb, [o](size_t n, double v) { o[n] = float(v); }, par,
                         NoBlockKernel());
            else
                fill_box_staggered(dg->constTree(), bb,
                                   [o, a](size_t n, double v, const double *nb) {
                                       o[n] = 0.5f * (float(v) + float(nb[a]));
                                   },
                                   par);
        } else {
            throw wrong_type(path, g, "float or double");
        }
        return;
    }
    if (axis != -1 && axis != 3) throw std::runtime_error("invalid: vec3 staggering out of range");
    // split into the three SoA outputs while copying (Vec3d: via Vec3f, as before)
    const SplitStore split{{out[0], out[1], out[2]}};
    // staggered: x(c) = 0.5 (U(c).x + U(c + e_x).x), y with e_y, z with e_z (components as float first)
    float *const *p = split.p;
    auto avg = [p](size_t i, const auto &v, const auto *nb) {
        for (int a = 0; a < 3; ++a) p[a][i] = 0.5f * (float(v[a]) + float(nb[a][a]));
    };
    if (auto vg = as<Vec3SGrid>(g)) {
        if (axis < 0 && avx2)
            fill_box(vg->constTree(), bb, split, par, blocks);
        else if (axis < 0)
            fill_box(vg->constTree(), bb, split, par, NoBlockKernel());
        else
            fill_box_staggered(vg->constTree(), bb, avg, par);
    } else if (auto dg = as<Vec3DGrid>(g)) {
        if (axis < 0)
            fill_box(dg->constTree(), bb, [&](size_t i, const Vec3d &v) { split(i, Vec3f(v)); }, par,
                     NoBlockKernel());
        else
            fill_box_staggered(dg->constTree(), bb, avg, par);
    } else {
        throw wrong_type(path, g, "vec3s or vec3d");
    }
}

void read_grid_dense_kernel(VdbFile &vf, rust::Str grid_, rust::Slice<const int32_t> bbox, bool vec3,
                            int8_t axis, uint8_t kernel, rust::Slice<float> x, rust::Slice<float> y,
                            rust::Slice<float> z) {
    auto &f = *vf.impl;
    if (kernel > uint8_t(FillKernel::Avx2)) throw std::runtime_error("invalid: unknown fill kernel");
    std::string grid = s(grid_);
    guarded(f.path + ": grid '" + grid + "'", [&] {
        CoordBBox bb = to_bbox(bbox);
        size_t n = bbox_len(bb);
        if (n != x.size() || (vec3 && (n != y.size() || n != z.size())))
            throw std::runtime_error("invalid: output size mismatch");
        if (n == 0) return;
        GridBase::Ptr g = read_grid(f, grid);
        float *const out[3] = {x.data(), vec3 ? y.data() : nullptr, vec3 ? z.data() : nullptr};
        fill_grid(*g, bb, vec3, axis, out, Par{true, 0}, f.path, FillKernel(kernel));
    });
}

void read_grid_dense(VdbFile &vf, rust::Str grid, rust::Slice<const int32_t> bbox, bool vec3,
                     int8_t axis, rust::Slice<float> x, rust::Slice<float> y, rust::Slice<float> z) {
    read_grid_dense_kernel(vf, grid, bbox, vec3, axis, uint8_t(FillKernel::Auto), x, y, z);
}

// ---- the direct decoder: float and vec3s grids of the standard 5-4-3 tree (full or half
// floats), read from the file's bytes (the isolated reader's mapping) straight into the dense box.
//
// OpenVDB's read builds the whole tree first (one allocation per leaf, every byte through an
// istream, a temporary buffer per compressed chunk) and the fill then copies the tree into the
// box, each leaf buffer cold again. This decoder walks the same structure the header pass walked
// (src/vdb/header.rs, which has already checked every size and chunk of the grid): the topology
// (root tiles, the two internal levels with their tile values, the leaves' value masks), then
// the leaf buffers in file order, each decoded into one small buffer and copied into the box at
// once with fill_box's block copy (the same kernels). The decoding is io::readCompressedValues's,
// step for step: the per-node flag, the inactive value(s) and selection mask, the active values
// of a mask-compressed node, the chunk (blosc, zip, or raw; a negative size for a raw chunk), half
// floats widened by the same conversion (Imath's half -> float), inactive values restored in the
// same order. Blocks of the box no leaf covers take the value OpenVDB's accessor returns there:
// the lower internal node's tile, else the upper one's, else a root tile, else the background.
// So every voxel gets the bits tools::copyToDense / fill_box gives (tested against it on every
// file the tests have and on written cases of each flag, compression and tile level).
//
// Anything else (other value types or trees, staggered grids, an instanced grid, a grid the
// header pass did not walk to its end) is not decoded here: the caller reads it with OpenVDB.
// A chunk that does not decode (or any inconsistency) throws DirectFail; the isolated reader then
// reads the grid with OpenVDB, whose result or error is the one the file always had.
namespace direct {

struct DirectFail : std::runtime_error {
    using std::runtime_error::runtime_error;
};

// A bounds-checked cursor over file bytes [p, e).
struct Cur {
    const uint8_t *p, *e;
    const uint8_t *take(size_t n) {
        if (size_t(e - p) < n) throw DirectFail("a chunk runs past the grid's bytes");
        const uint8_t *r = p;
        p += n;
        return r;
    }
    template <typename T> T get() {
        T v;
        std::memcpy(&v, take(sizeof v), sizeof v);
        return v;
    }
};

inline bool bit(const uint8_t *m, size_t i) { return (m[i >> 3] >> (i & 7)) & 1; }

inline uint64_t word(const uint8_t *m, size_t w) {
    uint64_t x;
    std::memcpy(&x, m + 8 * w, 8);
    return x;
}

// Set bits of a mask of `bytes` bytes (a multiple of 8: node masks are u64 words). This file is
// built for the x86-64 baseline, where __builtin_popcountll is a call into libgcc per word
// (1.1 % of the reader's samples); CPUs with the POPCNT instruction (every one with AVX2) count
// with it.
#if defined(__x86_64__)
__attribute__((target("popcnt"))) static size_t count_on_popcnt(const uint8_t *m, size_t bytes) {
    size_t n = 0;
    for (size_t i = 0; i < bytes / 8; ++i) n += size_t(__builtin_popcountll(word(m, i)));
    return n;
}
static const bool has_popcnt = __builtin_cpu_supports("popcnt");
#endif
inline size_t count_on(const uint8_t *m, size_t bytes) {
#if defined(__x86_64__)
    if (has_popcnt) return count_on_popcnt(m, bytes);
#endif
    size_t n = 0;
    for (size_t i = 0; i < bytes / 8; ++i) n += size_t(__builtin_popcountll(word(m, i)));
    return n;
}

template <typename V> struct HalfOf;
template <> struct HalfOf<float> { using T = math::half; };
template <> struct HalfOf<Vec3f> { using T = math::Vec3<math::half>; };

constexpr uint32_t kZip = io::COMPRESS_ZIP, kMask = io::COMPRESS_ACTIVE_MASK,
                   kBlosc = io::COMPRESS_BLOSC;

// ---- blosc chunks as OpenVDB writes them (io::bloscToStream: blosc 1 format, LZ4, byte shuffle
// of 4-byte elements, one block of the whole buffer), decoded here as libblosc 1.21's
// blosc_decompress_ctx decodes them, without its per-call work (a temporary block allocated and
// freed per chunk, an incompressible split copied into it before the unshuffle), which was about
// as much of the reader's time as LZ4 itself: the header fields checked as blosc checks them (its
// version, the compressor and its version, the flags, the sizes as the signed 32-bit values it
// reads), the splits (one per byte of the type when the block has at least 128 elements and the
// header does not say "not split", else one) with their offsets and sizes checked against the
// chunk as blosc checks them, each split LZ4_decompress_safe'd (the function blosc calls, with
// the same arguments) or, stored raw (its size equal to the split's), read in place; then the
// bytes unshuffled into the destination; a chunk blosc stored as it is ("memcpyed": an
// incompressible or short buffer) is copied, as blosc copies it. Any other chunk (another
// compressor, a bit-shuffled chunk, another type size, several blocks, a block not a multiple of
// 4 bytes), and
// any chunk that does not decode here, is handed to blosc_decompress_ctx, whose verdict is then
// the answer: so this gives blosc's bytes where blosc decodes, and an error where it does not.

// liblz4's block decoder (the library libblosc links; declared here, so liblz4-dev is not needed)
extern "C" int LZ4_decompress_safe(const char *src, char *dst, int compressedSize, int dstCapacity);

inline int32_t le_i32(const uint8_t *p) {
    int32_t v;
    std::memcpy(&v, p, 4);
    return v;
}

#if defined(__x86_64__)
// unshuffle4's first elements, 32 at a time: the bytes interleaved within each 128-bit lane (the
// low lane's elements 0-15 of the 32, the high lane's 16-31), then the lanes put in order; the
// count done.
__attribute__((target("avx2"))) static size_t unshuffle4_avx2(const uint8_t *const plane[4], size_t N, uint8_t *dst) {
    size_t i = 0;
    for (; i + 32 <= N; i += 32) {
        const __m256i a = _mm256_loadu_si256(reinterpret_cast<const __m256i *>(plane[0] + i)),
                      b = _mm256_loadu_si256(reinterpret_cast<const __m256i *>(plane[1] + i)),
                      c = _mm256_loadu_si256(reinterpret_cast<const __m256i *>(plane[2] + i)),
                      d = _mm256_loadu_si256(reinterpret_cast<const __m256i *>(plane[3] + i));
        const __m256i ab0 = _mm256_unpacklo_epi8(a, b), ab1 = _mm256_unpackhi_epi8(a, b),
                      cd0 = _mm256_unpacklo_epi8(c, d), cd1 = _mm256_unpackhi_epi8(c, d);
        const __m256i e0 = _mm256_unpacklo_epi16(ab0, cd0), e1 = _mm256_unpackhi_epi16(ab0, cd0),
                      e2 = _mm256_unpacklo_epi16(ab1, cd1), e3 = _mm256_unpackhi_epi16(ab1, cd1);
        __m256i *o = reinterpret_cast<__m256i *>(dst + 4 * i);
        _mm256_storeu_si256(o, _mm256_permute2x128_si256(e0, e1, 0x20));
        _mm256_storeu_si256(o + 1, _mm256_permute2x128_si256(e2, e3, 0x20));
        _mm256_storeu_si256(o + 2, _mm256_permute2x128_si256(e0, e1, 0x31));
        _mm256_storeu_si256(o + 3, _mm256_permute2x128_si256(e2, e3, 0x31));
    }
    return i;
}
static const bool unshuffle_avx2 = cpu_has_avx2();
#endif

// blosc's unshuffle of 4-byte elements: dst[4 i + b] = plane[b][i] for the N elements (AVX2 or
// SSE2 for runs of 32 or 16, byte by byte for the rest).
inline void unshuffle4(const uint8_t *const plane[4], size_t N, uint8_t *dst) {
    size_t i = 0;
#if defined(__x86_64__)
    if (unshuffle_avx2) i = unshuffle4_avx2(plane, N, dst);
#endif
#if defined(__SSE2__)
    for (; i + 16 <= N; i += 16) {
        const __m128i a = _mm_loadu_si128(reinterpret_cast<const __m128i *>(plane[0] + i)),
                      b = _mm_loadu_si128(reinterpret_cast<const __m128i *>(plane[1] + i)),
                      c = _mm_loadu_si128(reinterpret_cast<const __m128i *>(plane[2] + i)),
                      d = _mm_loadu_si128(reinterpret_cast<const __m128i *>(plane[3] + i));
        const __m128i ab0 = _mm_unpacklo_epi8(a, b), ab1 = _mm_unpackhi_epi8(a, b),
                      cd0 = _mm_unpacklo_epi8(c, d), cd1 = _mm_unpackhi_epi8(c, d);
        __m128i *o = reinterpret_cast<__m128i *>(dst + 4 * i);
        _mm_storeu_si128(o, _mm_unpacklo_epi16(ab0, cd0));
        _mm_storeu_si128(o + 1, _mm_unpackhi_epi16(ab0, cd0));
        _mm_storeu_si128(o + 2, _mm_unpacklo_epi16(ab1, cd1));
        _mm_storeu_si128(o + 3, _mm_unpackhi_epi16(ab1, cd1));
    }
#endif
    for (; i < N; ++i)
        for (int b = 0; b < 4; ++b) dst[4 * i + size_t(b)] = plane[b][i];
}

// The chunk of OpenVDB's kind decoded into dst (true), or false: not of that kind, or it does
// not decode (the caller then asks blosc). `src` holds the chunk's n bytes; the caller checked
// that its header's compressed size is n and its uncompressed size `bytes`.
inline bool blosc_own(const uint8_t *src, size_t n, char *dst, size_t bytes, std::vector<uint8_t> &lz) {
    constexpr uint8_t kShuffle = 0x1, kMemcpyed = 0x2, kBitshuffle = 0x4, kFuture = 0x8,
                      kDontSplit = 0x10;
    const uint8_t version = src[0], versionlz = src[1], flags = src[2], typesize = src[3];
    // sizes blosc reads as int32: kept well inside (no sign or overflow differences)
    if (n > (size_t(1) << 29) || bytes == 0 || bytes > (size_t(1) << 29)) return false;
    const int32_t cbytes = int32_t(n), blocksize = le_i32(src + 8);
    if (version != 2 || (flags & kFuture) || typesize == 0 || blocksize <= 0 || size_t(blocksize) > bytes)
        return false;
    if (flags & kMemcpyed) {
        // stored as it is (blosc's verdict for incompressible or short buffers, 30 % of the
        // chunks of a fire frame): the bytes after the header, whatever the block size
        if (n != bytes + 16) return false;
        std::memcpy(dst, src + 16, bytes);
        return true;
    }
    if (n < 20 || versionlz != 1 || (flags >> 5) != 1 || (flags & kBitshuffle) ||
        !(flags & kShuffle) || typesize != 4 || blocksize != int32_t(bytes) || bytes % 4)
        return false;
    // one block (nbytes == blocksize: no leftover), its start in bstarts[0]
    const size_t nsplits = !(flags & kDontSplit) && bytes / 4 >= 128 ? 4 : 1;
    const int32_t neblock = int32_t(bytes / nsplits);
    int32_t off = le_i32(src + 16);
    if (lz.size() < bytes) lz.resize(bytes);
    const uint8_t *part[4];
    for (size_t j = 0; j < nsplits; ++j) {
        if (off < 0 || off > cbytes - 4) return false;
        const int32_t cb = le_i32(src + off);
        off += 4;
        if (cb < 0 || cb > cbytes - off) return false;
        if (cb == neblock) {
            part[j] = src + off; // stored raw: read in place (blosc copies it first)
        } else {
            char *out = reinterpret_cast<char *>(lz.data()) + size_t(neblock) * j;
            if (LZ4_decompress_safe(reinterpret_cast<const char *>(src + off), out, cb, neblock) != neblock)
                return false;
            part[j] = reinterpret_cast<const uint8_t *>(out);
        }
        off += cb;
    }
    // the block's byte planes: one per split, or the one split's four quarters
    const size_t N = bytes / 4;
    const uint8_t *plane[4];
    for (size_t b = 0; b < 4; ++b) plane[b] = nsplits == 4 ? part[b] : part[0] + N * b;
    unshuffle4(plane, N, reinterpret_cast<uint8_t *>(dst));
    return true;
}

// Counts for the tests: chunks decoded by blosc_own, chunks handed to blosc; and, when `check`
// is set, every chunk blosc_own decodes is decoded by blosc too and the two compared.
struct BloscStats {
    bool check = false;
    uint64_t own = 0, blosc = 0;
};
inline BloscStats &blosc_stats() {
    static thread_local BloscStats st;
    return st;
}

// A blosc chunk (n bytes at src, header checked against n and `bytes` by the caller) into dst:
// true when it decodes to `bytes` bytes (blosc_own's, else blosc_decompress_ctx's).
inline bool blosc_chunk(const uint8_t *src, size_t n, char *dst, size_t bytes, std::vector<uint8_t> &lz) {
    BloscStats &st = blosc_stats();
    if (blosc_own(src, n, dst, bytes, lz)) {
        ++st.own;
        if (st.check) {
            std::vector<char> ref(bytes);
            if (int64_t(blosc_decompress_ctx(src, ref.data(), bytes, 1)) != int64_t(bytes) ||
                std::memcmp(ref.data(), dst, bytes) != 0)
                throw std::logic_error("a blosc chunk decoded otherwise than by blosc");
        }
        return true;
    }
    ++st.blosc;
    return int64_t(blosc_decompress_ctx(src, dst, bytes, 1)) == int64_t(bytes);
}

template <typename V> struct Decoder {
    using H = typename HalfOf<V>::T;
    Cur c{nullptr, nullptr};
    uint32_t comp = 0;
    bool half = false;
    V bg = V(0);
    std::vector<V> active;  // a mask-compressed node's active values
    std::vector<H> halves;  // half values before widening
    std::vector<uint8_t> lz; // a blosc chunk's decompressed (shuffled) bytes

    // io::readData (through HalfReader when `half`): `count` values into dst; a null dst only
    // moves past them (OpenVDB's seek).
    void data(V *dst, size_t count) {
        if (!half) return chunk(reinterpret_cast<char *>(dst), sizeof(V) * count);
        if (count < 1) return; // HalfReader reads nothing for no values
        if (!dst) return chunk(nullptr, sizeof(H) * count);
        halves.resize(count);
        chunk(reinterpret_cast<char *>(halves.data()), sizeof(H) * count);
        std::copy(halves.begin(), halves.begin() + ptrdiff_t(count), dst);
    }

    // One value chunk of `bytes` uncompressed bytes (bloscFromStream / unzipFromStream / raw)
    // into dst, or past it when dst is null (its sizes checked, nothing decompressed).
    void chunk(char *dst, size_t bytes) {
        if (!(comp & (kBlosc | kZip))) {
            const uint8_t *raw = c.take(bytes);
            if (dst) std::memcpy(dst, raw, bytes);
            return;
        }
        const int64_t n = c.get<int64_t>();
        if (n <= 0) {
            if (uint64_t(0) - uint64_t(n) != uint64_t(bytes))
                throw DirectFail("a raw chunk of another size than its values");
            const uint8_t *raw = c.take(bytes);
            if (dst) std::memcpy(dst, raw, bytes);
            return;
        }
        const uint8_t *src = c.take(size_t(n));
        if (!dst) return;
        if (comp & kBlosc) {
            // the header pass checked the blosc header against the chunk; checked again here
            // because blosc reads as many bytes as its header says
            if (n < 16) throw DirectFail("a blosc chunk shorter than its header");
            uint32_t nbytes, cbytes;
            std::memcpy(&nbytes, src + 4, 4);
            std::memcpy(&cbytes, src + 12, 4);
            if (uint64_t(cbytes) != uint64_t(n) || uint64_t(nbytes) != uint64_t(bytes))
                throw DirectFail("a blosc chunk whose header does not match it");
            if (!blosc_chunk(src, size_t(n), dst, bytes, lz))
                throw DirectFail("a blosc chunk that does not decompress");
        } else {
            uLongf out = uLongf(bytes);
            if (uncompress(reinterpret_cast<Bytef *>(dst), &out, src, uLong(n)) != Z_OK ||
                out != uLongf(bytes))
                throw DirectFail("a zip chunk that does not decompress");
        }
    }

    // io::readCompressedValues into dest[0..N) for a node whose value mask is `mask`; a null
    // dest only moves past the node's values (the chunk sizes checked, nothing decoded).
    void values(V *dest, size_t N, const uint8_t *mask) {
        const uint8_t meta = c.get<uint8_t>();
        if (meta > 6) throw DirectFail("a value compression flag above 6");
        V in1 = bg, in0 = meta == 0 ? bg : math::negative(bg);
        if (meta == 2 || meta == 4 || meta == 5) {
            in0 = c.get<V>();
            if (meta == 5) in1 = c.get<V>();
        }
        const uint8_t *sel = (meta >= 3 && meta <= 5) ? c.take(N / 8) : nullptr;
        const size_t count = (comp & kMask) && meta != 6 ? count_on(mask, N / 8) : N;
        if (count == N || !dest) return data(dest, count);
        active.resize(std::max<size_t>(count, 1)); // never a null destination
        data(active.data(), count);
        // the active values in mask order, the inactive ones in1 where the selection mask is
        // set, else in0: word by word (N is a multiple of 64), a full word's 64 values at once,
        // else the inactive value(s) first and the active values over them at the set bits.
        // count is the mask's popcount here (count < N), so t never passes it.
        const V *a = active.data();
        for (size_t w = 0; w < N / 64; ++w) {
            uint64_t m = word(mask, w);
            V *d = dest + 64 * w;
            if (m == ~uint64_t(0)) {
                std::copy(a, a + 64, d);
                a += 64;
                continue;
            }
            if (sel) {
                const uint64_t s = word(sel, w);
                for (int i = 0; i < 64; ++i) d[i] = (s >> i) & 1 ? in1 : in0;
            } else {
                std::fill(d, d + 64, in0);
            }
            for (; m; m &= m - 1) d[__builtin_ctzll(m)] = *a++;
        }
    }
};

// The decoded topology of one grid: what a block without a leaf reads.
template <typename V> struct Topo {
    struct Tile {
        Coord o;
        V v;
    };
    struct Upper { // InternalNode<., 5>: 32^3 slots of 128^3 voxels
        Coord o;
        const uint8_t *child; // 4096 bytes in the file
        size_t vals;          // first of its 32768 values in `values`
        size_t lower0;        // index of its first child in `lowers`
    };
    struct Lower { // InternalNode<Leaf, 4>: 16^3 slots of 8^3 voxels
        Coord o;
        const uint8_t *child; // 512 bytes
        size_t vals;          // first of its 4096 values
    };
    struct Leaf {
        Coord o;
        const uint8_t *mask; // 64 bytes (the topology's value mask)
    };
    std::vector<Tile> tiles;
    std::vector<Upper> uppers;
    std::vector<Lower> lowers;
    std::vector<Leaf> leaves;
    std::vector<V> values;
    void clear() {
        tiles.clear();
        uppers.clear();
        lowers.clear();
        leaves.clear();
        values.clear();
    }

    // the root's entries (tiles and upper nodes) by origin, for a binary search per lookup
    struct Entry {
        Coord o;
        bool upper;
        size_t idx;
        bool operator<(const Entry &e) const { return o < e.o; }
    };
    std::vector<Entry> root;
    // per upper node, the set child bits before each 64-bit word of its child mask
    std::vector<uint32_t> before;

    // After the topology: the root's table sorted, the child-count prefixes.
    void index() {
        root.clear();
        for (size_t i = 0; i < tiles.size(); ++i) root.push_back({tiles[i].o, false, i});
        for (size_t i = 0; i < uppers.size(); ++i) root.push_back({uppers[i].o, true, i});
        std::sort(root.begin(), root.end());
        before.resize(uppers.size() * 512);
        for (size_t u = 0; u < uppers.size(); ++u) {
            uint32_t n = 0;
            for (size_t w = 0; w < 512; ++w) {
                before[u * 512 + w] = n;
                uint64_t x;
                std::memcpy(&x, uppers[u].child + 8 * w, 8);
                n += uint32_t(__builtin_popcountll(x));
            }
        }
    }

    // The value at `o` (a block origin no leaf covers), as the accessor's getValue finds it:
    // the root entry whose 4096^3 region holds `o` (the root's key: o with its low 12 bits
    // cleared), then the upper node's slot, then the lower node's; O(log entries) per block.
    V value_at(const Coord &o, const V &bg) const {
        const Coord key(o.x() & ~4095, o.y() & ~4095, o.z() & ~4095);
        auto it = std::lower_bound(root.begin(), root.end(), Entry{key, false, 0});
        if (it == root.end() || it->o != key) return bg;
        if (!it->upper) return tiles[it->idx].v;
        const size_t ui = it->idx;
        const Upper &u = uppers[ui];
        const size_t i = size_t((o.x() - u.o.x()) >> 7) << 10 | size_t((o.y() - u.o.y()) >> 7) << 5 |
                         size_t((o.z() - u.o.z()) >> 7);
        if (!bit(u.child, i)) return values[u.vals + i];
        // the lower node: the children of `u` are in `lowers` in slot order from lower0
        uint64_t w;
        std::memcpy(&w, u.child + 8 * (i >> 6), 8);
        const size_t k = u.lower0 + before[ui * 512 + (i >> 6)] +
                         size_t(__builtin_popcountll(w & ((uint64_t(1) << (i & 63)) - 1)));
        const Lower &l = lowers[k];
        const size_t m = size_t((o.x() - l.o.x()) >> 3) << 8 | size_t((o.y() - l.o.y()) >> 3) << 4 |
                         size_t((o.z() - l.o.z()) >> 3);
        if (bit(l.child, m)) throw DirectFail("a leaf block left unfilled");
        return values[l.vals + m];
    }
};

template <typename V> struct State {
    Decoder<V> dec;
    Topo<V> topo;
    std::vector<size_t> slot;          // per box block: its leaf, or none
    std::vector<const uint8_t *> at;   // per leaf: where its buffer starts (after the mask)
    std::vector<size_t> outside;       // leaves outside the box
};

template <typename V> State<V> &state() {
    static thread_local State<V> st;
    return st;
}

// Decode grid `g` of `file` into `bb`: `store(n, v)` and `block` as fill_box's.
template <typename V, typename Store, typename Block>
void fill(const uint8_t *file, size_t len, const GridPlanC &g, bool half, const CoordBBox &bb,
          const Store &store, const Block &block) {
    State<V> &st = state<V>();
    Decoder<V> &dec = st.dec;
    Topo<V> &topo = st.topo;
    topo.clear();
    if (g.grid_pos + 4 > len || g.root_at < g.grid_pos + 4 + sizeof(V) || g.root_at > g.block_pos ||
        g.block_pos > g.end_pos || g.end_pos > len)
        throw DirectFail("a grid plan outside the file");
    std::memcpy(&dec.comp, file + g.grid_pos, 4);
    dec.half = half;
    // the topology: background, root tiles and children, the internal nodes, the leaf masks
    dec.c = Cur{file + (g.root_at - sizeof(V)), file + g.block_pos};
    Cur &c = dec.c;
    dec.bg = c.get<V>();
    const uint32_t ntiles = c.get<uint32_t>(), nchildren = c.get<uint32_t>();
    auto coord = [&c] {
        const int32_t x = c.get<int32_t>(), y = c.get<int32_t>(), z = c.get<int32_t>();
        return Coord(x, y, z);
    };
    for (uint32_t t = 0; t < ntiles; ++t) {
        const Coord o = coord();
        const V v = c.get<V>();
        c.take(1); // active or not: getValue does not ask
        topo.tiles.push_back({o, v});
    }
    for (uint32_t r = 0; r < nchildren; ++r) {
        const Coord uo = coord();
        const uint8_t *child = c.take(4096), *vmask = c.take(4096);
        const size_t uv = topo.values.size();
        topo.values.resize(uv + 32768);
        dec.values(topo.values.data() + uv, 32768, vmask);
        topo.uppers.push_back({uo, child, uv, topo.lowers.size()});
        for (size_t i = 0; i < 32768; ++i) {
            if (!bit(child, i)) continue;
            const Coord lo = uo + Coord(int(i >> 10) << 7, int((i >> 5) & 31) << 7, int(i & 31) << 7);
            const uint8_t *lchild = c.take(512), *lmask = c.take(512);
            const size_t lv = topo.values.size();
            topo.values.resize(lv + 4096);
            dec.values(topo.values.data() + lv, 4096, lmask);
            topo.lowers.push_back({lo, lchild, lv});
            for (size_t j = 0; j < 4096; ++j) {
                if (!bit(lchild, j)) continue;
                const Coord fo = lo + Coord(int(j >> 8) << 3, int((j >> 4) & 15) << 3, int(j & 15) << 3);
                topo.leaves.push_back({fo, c.take(64)});
            }
        }
    }
    if (c.p != c.e) throw DirectFail("the topology does not end where the leaf data starts");
    topo.index();
    // where each leaf's buffer starts (a pass over the sizes only), so that the leaves are
    // decoded in the box's block order, x fastest: x-neighbour blocks share the output's cache
    // lines (a row of 8 floats is half a line), which are then completed while still cached; in
    // the file's order (z fastest) a line's second half came 256 leaves later, after its first
    // half had been written back
    const Coord lo = bb.min(), hi = bb.max();
    const Coord b0(lo.x() & ~7, lo.y() & ~7, lo.z() & ~7);
    // in 64 bits: a box may span the whole int32 range (b0 is up to 7 below its minimum)
    const int64_t bx = (int64_t(hi.x()) - b0.x()) / 8 + 1, by = (int64_t(hi.y()) - b0.y()) / 8 + 1,
                  bz = (int64_t(hi.z()) - b0.z()) / 8 + 1;
    constexpr size_t none = ~size_t(0);
    st.slot.assign(size_t(bx * by * bz), none);
    st.at.resize(topo.leaves.size());
    st.outside.clear();
    c = Cur{file + g.block_pos, file + g.end_pos};
    for (size_t n = 0; n < topo.leaves.size(); ++n) {
        const auto &leaf = topo.leaves[n];
        c.take(64); // the buffer's copy of the value mask (OpenVDB seeks over it too)
        st.at[n] = c.p;
        dec.values(nullptr, 512, leaf.mask);
        const int64_t i = (int64_t(leaf.o.x()) - b0.x()) >> 3, j = (int64_t(leaf.o.y()) - b0.y()) >> 3,
                      k = (int64_t(leaf.o.z()) - b0.z()) >> 3;
        if (i < 0 || j < 0 || k < 0 || i >= bx || j >= by || k >= bz)
            st.outside.push_back(n);
        else
            st.slot[size_t(i + bx * (j + by * k))] = n;
    }
    if (c.p != c.e) throw DirectFail("the leaf data does not end where the grid ends");
    alignas(64) V buf[512];
    const uint8_t *end = file + g.end_pos;
    // leaves outside the box are decoded too: OpenVDB decodes every leaf, so a chunk that does
    // not decode fails the read either way
    for (size_t n : st.outside) {
        c = Cur{st.at[n], end};
        dec.values(buf, 512, topo.leaves[n].mask);
    }
    const size_t blocks = st.slot.size();
    size_t next = none; // the next block's leaf, whose first bytes are prefetched
    for (size_t b = 0; b < blocks && next == none; ++b) next = st.slot[b];
    for (int64_t k = 0, b = 0; k < bz; ++k)
        for (int64_t j = 0; j < by; ++j)
            for (int64_t i = 0; i < bx; ++i, ++b) {
                const Coord o(int(b0.x() + 8 * i), int(b0.y() + 8 * j), int(b0.z() + 8 * k));
                const size_t n = st.slot[size_t(b)];
                if (n == none) {
                    copy_block<8>(static_cast<const V *>(nullptr), topo.value_at(o, dec.bg), o, bb,
                                  store, block);
                    continue;
                }
                for (size_t q = size_t(b) + 1; q < blocks; ++q)
                    if (st.slot[q] != none) {
                        const uint8_t *p = st.at[st.slot[q]];
                        for (int l = 0; l < 4; ++l) __builtin_prefetch(p + 64 * l);
                        break;
                    }
                c = Cur{st.at[n], end};
                dec.values(buf, 512, topo.leaves[n].mask);
                copy_block<8>(static_cast<const V *>(buf), V(), o, bb, store, block);
            }
}

} // namespace direct

// Decode `g` (a plan of the header pass over `file`) into the box `bb` when it is a grid the
// direct decoder reads (see above): true when done, false when the caller must read it with
// OpenVDB; throws direct::DirectFail when the grid does not decode (the caller falls back too).
bool direct_fill(const uint8_t *file, size_t len, const GridPlanC &g, const CoordBBox &bb, bool vec3,
                 int axis, float *const out[3], FillKernel kernel) {
    if (axis != -1) return false; // staggered grids: fill_box_staggered on OpenVDB's tree
    const std::string type(g.grid_type.data(), g.grid_type.size());
    bool half;
    if (type == (vec3 ? "Tree_vec3s_5_4_3" : "Tree_float_5_4_3"))
        half = false;
    else if (type == (vec3 ? "Tree_vec3s_5_4_3_HalfFloat" : "Tree_float_5_4_3_HalfFloat"))
        half = true;
    else
        return false;
    const bool avx2 = use_avx2(kernel);
    const Avx2Blocks blocks{bb, out};
    if (!vec3) {
        float *o = out[0];
        auto store = [o](size_t n, float v) { o[n] = v; };
        if (avx2)
            direct::fill<float>(file, len, g, half, bb, store, blocks);
        else
            direct::fill<float>(file, len, g, half, bb, store, NoBlockKernel());
        return true;
    }
    const SplitStore split{{out[0], out[1], out[2]}};
    if (avx2)
        direct::fill<Vec3f>(file, len, g, half, bb, split, blocks);
    else
        direct::fill<Vec3f>(file, len, g, half, bb, split, NoBlockKernel());
    return true;
}

rust::Vec<uint64_t> direct_blosc_counts(bool check) {
    direct::BloscStats &st = direct::blosc_stats();
    rust::Vec<uint64_t> v;
    v.push_back(st.own);
    v.push_back(st.blosc);
    st = direct::BloscStats();
    st.check = check;
    return v;
}

int32_t blosc_chunk_decode(rust::Slice<const uint8_t> chunk, bool own, rust::Slice<uint8_t> out) {
    const size_t n = chunk.size(), bytes = out.size();
    const uint8_t *src = chunk.data();
    // Decoder::chunk's checks before blosc sees the chunk
    if (n < 16) return -2;
    uint32_t nbytes, cbytes;
    std::memcpy(&nbytes, src + 4, 4);
    std::memcpy(&cbytes, src + 12, 4);
    if (uint64_t(cbytes) != uint64_t(n) || uint64_t(nbytes) != uint64_t(bytes)) return -2;
    char *dst = reinterpret_cast<char *>(out.data());
    if (own) {
        std::vector<uint8_t> lz;
        return direct::blosc_own(src, n, dst, bytes, lz) ? 1 : 0;
    }
    return int64_t(blosc_decompress_ctx(src, dst, bytes, 1)) == int64_t(bytes) ? 1 : -1;
}

FileMap::~FileMap() { reset(); }

void FileMap::reset() {
    if (at) munmap(const_cast<uint8_t *>(at), len);
    at = nullptr;
    len = 0;
}

bool FileMap::map(const std::string &path) {
    reset();
    int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
    if (fd < 0) return false;
    struct stat st;
    if (fstat(fd, &st) == 0 && st.st_size > 0) {
        void *m = mmap(nullptr, size_t(st.st_size), PROT_READ, MAP_PRIVATE, fd, 0);
        if (m != MAP_FAILED) {
            at = static_cast<const uint8_t *>(m);
            len = size_t(st.st_size);
        }
    }
    ::close(fd);
    if (at) populate();
    return at != nullptr;
}

void FileMap::populate() {
    // The header pass walks every leaf, so it faults in every page, one fault per 16 pages;
    // mapping them in one call instead costs 3.0 against 4.2 ms per 13.7 MB frame in the page
    // cache, unmap included (BENCHMARKS.md, issue 14 wave 24). Only for a file that starts with
    // VDB's magic number and is at most kPopulateMax bytes: a file the header pass refuses at
    // its first bytes (a sparse or foreign file of any size) costs no read of the rest, and a
    // larger one is faulted in as the pass reaches it. Advice only: a kernel without
    // MADV_POPULATE_READ (before 5.14), or a file shortened meanwhile, leaves the faults to the
    // pass, which reports such a file as before.
#ifndef MADV_POPULATE_READ
#define MADV_POPULATE_READ 22
#endif
    constexpr size_t kPopulateMax = size_t(1) << 28;
    constexpr int64_t kVdbMagic = 0x56444220;
    int64_t magic = 0;
    if (len < sizeof magic || len > kPopulateMax) return;
    std::memcpy(&magic, at, sizeof magic);
    if (magic != kVdbMagic) return;
    (void)madvise(const_cast<uint8_t *>(at), len, MADV_POPULATE_READ);
}

const GridPlanC *unique_plan(const rust::Vec<GridPlanC> &plans, const std::string &name) {
    const GridPlanC *found = nullptr;
    for (const auto &p : plans) {
        if (std::string(p.name.data(), p.name.size()) != name) continue;
        if (found) return nullptr; // two grids of that name: OpenVDB picks one
        found = &p;
    }
    return found;
}

bool read_grid_dense_direct(rust::Str path_, rust::Str grid_, rust::Slice<const int32_t> bbox, bool vec3,
                            int8_t axis, uint8_t kernel, rust::Slice<float> x, rust::Slice<float> y,
                            rust::Slice<float> z) {
    const std::string path = s(path_), grid = s(grid_);
    if (kernel > uint8_t(FillKernel::Avx2)) throw std::runtime_error("invalid: unknown fill kernel");
    return guarded(path + ": grid '" + grid + "'", [&] {
        CoordBBox bb = to_bbox(bbox);
        size_t n = bbox_len(bb);
        if (n != x.size() || (vec3 && (n != y.size() || n != z.size())))
            throw std::runtime_error("invalid: output size mismatch");
        FileMap fm;
        if (!fm.map(path)) throw std::runtime_error("invalid: the file cannot be mapped");
        rust::Vec<GridPlanC> plans;
        std::string refused(isolated_header_plan(rust::Str(path), rust::Slice<const uint8_t>(fm.at, fm.len),
                                                 plans));
        if (!refused.empty()) throw std::runtime_error(refused);
        const GridPlanC *g = unique_plan(plans, grid);
        if (!g || n == 0) return false;
        float *const out[3] = {x.data(), vec3 ? y.data() : nullptr, vec3 ? z.data() : nullptr};
        return direct_fill(fm.at, fm.len, *g, bb, vec3, axis, out, FillKernel(kernel));
    });
}

template <typename GridT> static GridStatsPlain scalar_stats(const GridT &g) {
    GridStatsPlain st;
    st.value_count = g.activeVoxelCount();
    double lo = std::numeric_limits<double>::infinity(), hi = -lo;
    for (auto it = g.cbeginValueOn(); it; ++it) {
        double v = double(*it);
        if (!std::isfinite(v)) {
            st.nonfinite += it.isVoxelValue() ? 1 : it.getVoxelCount();
            continue;
        }
        lo = std::min(lo, v);
        hi = std::max(hi, v);
    }
    if (lo <= hi) {
        st.min.push_back(lo);
        st.max.push_back(hi);
    }
    return st;
}

template <typename GridT> static GridStatsPlain vec_stats(const GridT &g) {
    GridStatsPlain st;
    st.value_count = g.activeVoxelCount();
    double inf = std::numeric_limits<double>::infinity();
    double lo[3] = {inf, inf, inf}, hi[3] = {-inf, -inf, -inf};
    for (auto it = g.cbeginValueOn(); it; ++it) {
        auto v = *it;
        if (!std::isfinite(double(v[0])) || !std::isfinite(double(v[1])) ||
            !std::isfinite(double(v[2]))) {
            st.nonfinite += it.isVoxelValue() ? 1 : it.getVoxelCount();
            continue;
        }
        for (int a = 0; a < 3; ++a) {
            lo[a] = std::min(lo[a], double(v[a]));
            hi[a] = std::max(hi[a], double(v[a]));
        }
    }
    if (lo[0] <= hi[0])
        for (int a = 0; a < 3; ++a) {
            st.min.push_back(lo[a]);
            st.max.push_back(hi[a]);
        }
    return st;
}

GridStatsPlain stats_of(const GridBase &g) {
    if (auto fg = as<FloatGrid>(g)) return scalar_stats(*fg);
    if (auto dg = as<DoubleGrid>(g)) return scalar_stats(*dg);
    if (auto ig = as<Int32Grid>(g)) return scalar_stats(*ig);
    if (auto vg = as<Vec3SGrid>(g)) return vec_stats(*vg);
    if (auto vd = as<Vec3DGrid>(g)) return vec_stats(*vd);
    GridStatsPlain st;
    st.value_count = g.activeVoxelCount();
    if (auto pg = as<points::PointDataGrid>(g)) st.value_count = points::pointCount(pg->constTree());
    return st;
}

StatsC to_stats(const GridStatsPlain &p) {
    StatsC st;
    st.value_count = p.value_count;
    st.nonfinite = p.nonfinite;
    for (double v : p.min) st.min.push_back(v);
    for (double v : p.max) st.max.push_back(v);
    return st;
}

StatsC grid_stats(VdbFile &vf, rust::Str grid_) {
    auto &f = *vf.impl;
    std::string grid = s(grid_);
    return guarded(f.path + ": grid '" + grid + "'", [&] { return to_stats(stats_of(*read_grid(f, grid))); });
}

void drop_page_cache(rust::Str path_) {
    std::string path = s(path_);
    int fd = open(path.c_str(), O_RDONLY | O_CLOEXEC);
    if (fd < 0) throw std::runtime_error("io: " + path + ": cannot open");
    // written pages must be clean before they can be dropped
    fdatasync(fd);
    int r = posix_fadvise(fd, 0, 0, POSIX_FADV_DONTNEED);
    close(fd);
    if (r != 0) throw std::runtime_error("io: " + path + ": posix_fadvise failed");
}

double bench_bare_read(rust::Str path_, rust::Str a, rust::Str b, rust::Str vel) {
    std::string path = s(path_);
    return guarded(path, [&] {
        init_once();
        io::File file(path);
        file.open(false);
        auto ga = gridPtrCast<FloatGrid>(file.readGrid(s(a)));
        auto gb = gridPtrCast<FloatGrid>(file.readGrid(s(b)));
        auto gv = gridPtrCast<Vec3SGrid>(file.readGrid(s(vel)));
        if (!ga || !gb || !gv) throw std::runtime_error("invalid: unexpected grid types");
        CoordBBox bb = ga->evalActiveVoxelBoundingBox();
        bb.expand(gb->evalActiveVoxelBoundingBox());
        bb.expand(gv->evalActiveVoxelBoundingBox());
        size_t n = bbox_len(bb);
        std::vector<float> da(n), db(n);
        std::vector<Vec3f> dv(n);
        dense_into(*ga, bb, da.data());
        dense_into(*gb, bb, db.data());
        dense_into(*gv, bb, dv.data());
        double sum = 0;
        for (size_t i = 0; i < n; ++i)
            sum += double(da[i]) + double(db[i]) + double(dv[i][0]) + double(dv[i][1]) +
                   double(dv[i][2]);
        return sum;
    });
}

} // namespace ffvdb


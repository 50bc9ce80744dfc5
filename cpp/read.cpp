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
#include <fcntl.h>
#include <unistd.h>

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

// Write every voxel of `bb` exactly once, x fastest: `store(n, v)` gets the linear index in the
// box and the tree's value there (the same values as tools::copyToDense: leaves are copied,
// active or not; a leaf-sized block with no leaf takes the tile / background value there). The box
// is cut into leaf-aligned 8^3 blocks processed in parallel (each block writes disjoint outputs,
// so the result does not depend on the split). No staging buffer and no pre-fill of the output.
template <typename TreeT, typename Store>
static void fill_box(const TreeT &tree, const CoordBBox &bb, const Store &store, Par par) {
    using LeafT = typename TreeT::LeafNodeType;
    constexpr int D = int(LeafT::DIM);
    constexpr int L = int(LeafT::LOG2DIM);
    const Coord lo = bb.min(), hi = bb.max();
    const Coord b0(lo.x() & ~(D - 1), lo.y() & ~(D - 1), lo.z() & ~(D - 1));
    const size_t bx = size_t((hi.x() - b0.x()) / D) + 1, by = size_t((hi.y() - b0.y()) / D) + 1,
                 bz = size_t((hi.z() - b0.z()) / D) + 1;
    const size_t nx = size_t(bb.dim().x()), slab = nx * size_t(bb.dim().y());
    par_blocks(bx * by * bz, par, [&](size_t b_begin, size_t b_end) {
        tree::ValueAccessor<const TreeT> acc(tree);
        for (size_t b = b_begin; b < b_end; ++b) {
            const Coord o(b0.x() + int(b % bx) * D, b0.y() + int((b / bx) % by) * D,
                          b0.z() + int(b / (bx * by)) * D);
            const int x0 = std::max(o.x(), lo.x()), x1 = std::min(o.x() + D - 1, hi.x());
            const int y0 = std::max(o.y(), lo.y()), y1 = std::min(o.y() + D - 1, hi.y());
            const int z0 = std::max(o.z(), lo.z()), z1 = std::min(o.z() + D - 1, hi.z());
            if (const LeafT *leaf = acc.probeConstLeaf(o)) {
                const auto *buf = leaf->buffer().data();
                for (int z = z0; z <= z1; ++z)
                    for (int y = y0; y <= y1; ++y) {
                        size_t n = size_t(x0 - lo.x()) + nx * size_t(y - lo.y()) +
                                   slab * size_t(z - lo.z());
                        const int s = ((y & (D - 1)) << L) | (z & (D - 1));
                        for (int x = x0; x <= x1; ++x, ++n) store(n, buf[((x & (D - 1)) << 2 * L) | s]);
                    }
            } else {
                const auto v = acc.getValue(o);
                for (int z = z0; z <= z1; ++z)
                    for (int y = y0; y <= y1; ++y) {
                        size_t n = size_t(x0 - lo.x()) + nx * size_t(y - lo.y()) +
                                   slab * size_t(z - lo.z());
                        for (int x = x0; x <= x1; ++x, ++n) store(n, v);
                    }
            }
        }
    });
}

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

void fill_grid(const GridBase &g, const CoordBBox &bb, bool vec3, int axis, float *const out[3],
               Par par, const std::string &path) {
    if (!vec3) {
        if (axis < -1 || axis > 2) throw std::runtime_error("invalid: staggered axis out of range");
        float *o = out[0];
        const int a = axis;
        if (auto fg = as<FloatGrid>(g)) {
            if (a < 0)
                fill_box(fg->constTree(), bb, [o](size_t n, float v) { o[n] = v; }, par);
            else // out(c) = 0.5 (U(c) + U(c + e_axis)) (module docs of src/vdb/mod.rs)
                fill_box_staggered(fg->constTree(), bb,
                                   [o, a](size_t n, float v, const float *nb) { o[n] = 0.5f * (v + nb[a]); },
                                   par);
        } else if (auto dg = as<DoubleGrid>(g)) {
            if (a < 0)
                fill_box(dg->constTree(), bb, [o](size_t n, double v) { o[n] = float(v); }, par);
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
    float *px = out[0], *py = out[1], *pz = out[2];
    // split into the three SoA outputs while copying (Vec3d: via Vec3f, as before)
    auto split = [=](size_t i, const Vec3f &v) {
        px[i] = v[0];
        py[i] = v[1];
        pz[i] = v[2];
    };
    // staggered: x(c) = 0.5 (U(c).x + U(c + e_x).x), y with e_y, z with e_z (components as float first)
    float *p[3] = {px, py, pz};
    auto avg = [p](size_t i, const auto &v, const auto *nb) {
        for (int a = 0; a < 3; ++a) p[a][i] = 0.5f * (float(v[a]) + float(nb[a][a]));
    };
    if (auto vg = as<Vec3SGrid>(g)) {
        if (axis < 0)
            fill_box(vg->constTree(), bb, split, par);
        else
            fill_box_staggered(vg->constTree(), bb, avg, par);
    } else if (auto dg = as<Vec3DGrid>(g)) {
        if (axis < 0)
            fill_box(dg->constTree(), bb, [&](size_t i, const Vec3d &v) { split(i, Vec3f(v)); }, par);
        else
            fill_box_staggered(dg->constTree(), bb, avg, par);
    } else {
        throw wrong_type(path, g, "vec3s or vec3d");
    }
}

void read_grid_dense(VdbFile &vf, rust::Str grid_, rust::Slice<const int32_t> bbox, bool vec3,
                     int8_t axis, rust::Slice<float> x, rust::Slice<float> y, rust::Slice<float> z) {
    auto &f = *vf.impl;
    std::string grid = s(grid_);
    guarded(f.path + ": grid '" + grid + "'", [&] {
        CoordBBox bb = to_bbox(bbox);
        size_t n = bbox_len(bb);
        if (n != x.size() || (vec3 && (n != y.size() || n != z.size())))
            throw std::runtime_error("invalid: output size mismatch");
        if (n == 0) return;
        GridBase::Ptr g = read_grid(f, grid);
        float *const out[3] = {x.data(), vec3 ? y.data() : nullptr, vec3 ? z.data() : nullptr};
        fill_grid(*g, bb, vec3, axis, out, Par{true, 0}, f.path);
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


// VDB points: write a PointDataGrid of flakes (P, v, id, age, life, pscale, temperature and the
// optional ember attributes orient (quats), w (vec3s), ash, stuck (int32)) and read any
// PointDataGrid back (missing attributes read as 0, missing ember attributes as empty columns;
// the attribute names found are returned).
#include "points.h"
#include <openvdb/points/PointAttribute.h>
#include <openvdb/points/PointConversion.h>
#include <openvdb/points/PointCount.h>
#include <openvdb/points/PointDataGrid.h>
#include <openvdb/tools/PointIndexGrid.h>
#include <openvdb/tree/LeafManager.h>
#include <cstring>
#include <tbb/parallel_for.h>

namespace ffvdb {

using namespace openvdb;

// The float attributes a flake has, in the order the writer appends them and the reader's columns
// (age, life, pscale, temperature) take them.
static const char *const FLOAT_ATTRS[4] = {"age", "life", "pscale", "temperature"};

// OpenVDB's own way, one populateAttribute per attribute from a copy of its column: the
// reference the fused pass below is tested against (the same file bytes).
template <typename T, typename Src>
static void populate(points::PointDataTree &tree, const tools::PointIndexTree &index,
                     const std::string &name, const Src &src) {
    std::vector<T> v(src.begin(), src.end());
    points::appendAttribute<T>(tree, name);
    points::PointAttributeVector<T> wrap(v);
    points::populateAttribute<points::PointDataTree, tools::PointIndexTree,
                              points::PointAttributeVector<T>>(tree, index, name, wrap);
}

static void populate_reference(points::PointDataTree &tree, const tools::PointIndexTree &itree,
                               const PointsIn &p) {
    size_t n = p.px.size();
    auto vec3 = [n](const float *x, const float *y, const float *z) {
        std::vector<Vec3f> v(n);
        for (size_t i = 0; i < n; ++i) v[i] = Vec3f(x[i], y[i], z[i]);
        return v;
    };
    populate<Vec3f>(tree, itree, "v", vec3(p.vx.data(), p.vy.data(), p.vz.data()));
    populate<int32_t>(tree, itree, "id", p.id);
    populate<float>(tree, itree, "age", p.age);
    populate<float>(tree, itree, "life", p.life);
    populate<float>(tree, itree, "pscale", p.pscale);
    populate<float>(tree, itree, "temperature", p.temperature);
    if (!p.qx.empty()) {
        std::vector<math::Quats> q(n);
        for (size_t i = 0; i < n; ++i) q[i] = math::Quats(p.qx[i], p.qy[i], p.qz[i], p.qw[i]);
        populate<math::Quats>(tree, itree, "orient", q);
        populate<Vec3f>(tree, itree, "w", vec3(p.wx.data(), p.wy.data(), p.wz.data()));
    }
    if (!p.cd.empty()) {
        std::vector<Vec3f> cv(n);
        for (size_t i = 0; i < n; ++i) cv[i] = Vec3f(p.cd[3 * i], p.cd[3 * i + 1], p.cd[3 * i + 2]);
        populate<Vec3f>(tree, itree, "Cd", cv);
    }
    if (!p.state.empty()) {
        std::vector<int32_t> ash(n), stuck(n);
        for (size_t i = 0; i < n; ++i) {
            ash[i] = (p.state[i] & p.ash_bit) != 0;
            stuck[i] = (p.state[i] & p.stuck_bit) != 0;
        }
        populate<int32_t>(tree, itree, "ash", ash);
        populate<int32_t>(tree, itree, "stuck", stuck);
    }
}

// The positions of the points, read from the three columns in place (what
// PointAttributeVector<Vec3f> gives OpenVDB from an interleaved copy).
struct ColumnPositions {
    using PosType = Vec3f;
    using value_type = Vec3f;
    const float *x, *y, *z;
    size_t n;
    size_t size() const { return n; }
    void getPos(size_t i, Vec3f &p) const { p = Vec3f(x[i], y[i], z[i]); }
};

// The values `at(i)` of one attribute (at descriptor position `pos`) for the points of `leaf`,
// in the order of the index leaf's `indices` (the order createPointDataGrid gave the leaf's
// points), then compacted: what OpenVDB's PopulateAttributeOp does, without its write handle's
// indirect call per value.
template <typename T, typename LeafT, typename IndexArrayT, typename At>
static void fill(LeafT &leaf, size_t pos, const IndexArrayT &indices, const At &at) {
    auto *typed = dynamic_cast<points::TypedAttributeArray<T> *>(&leaf.attributeArray(pos));
    if (!typed) throw std::runtime_error("invalid: an appended attribute has another type (internal error)");
    // the loop below sets every element when the leaf's indices are its points (as
    // createPointDataGrid makes them): the array is then allocated without the fill pass of its
    // uniform default; otherwise filled as OpenVDB does, so no element is ever left unset
    typed->expand(Index64(indices.size()) != Index64(typed->dataSize()));
    Index k = 0;
    for (const Index64 i : indices) typed->setUnsafe(k++, at(i));
    typed->compact();
}

// Every attribute appended (in the descriptor's order), then every leaf filled with all of them
// in one parallel pass over the leaves, from the columns in place: populateAttribute walks the
// index tree once per attribute (eleven times with the ember attributes), from a copy of every
// column; the file's bytes are the same.
static void populate_fused(points::PointDataTree &tree, const tools::PointIndexTree &itree,
                           const PointsIn &p) {
    const bool has_spin = !p.qx.empty(), has_cd = !p.cd.empty(), has_state = !p.state.empty();
    points::appendAttribute<Vec3f>(tree, "v");
    points::appendAttribute<int32_t>(tree, "id");
    for (const char *nm : FLOAT_ATTRS) points::appendAttribute<float>(tree, nm);
    if (has_spin) {
        points::appendAttribute<math::Quats>(tree, "orient");
        points::appendAttribute<Vec3f>(tree, "w");
    }
    if (has_cd) points::appendAttribute<Vec3f>(tree, "Cd");
    if (has_state) {
        points::appendAttribute<int32_t>(tree, "ash");
        points::appendAttribute<int32_t>(tree, "stuck");
    }
    tree::LeafManager<points::PointDataTree> leaves(tree);
    if (leaves.leafCount() > 0) {
        const auto &desc = leaves.leaf(0).attributeSet().descriptor();
        auto at = [&](const char *nm) { return desc.find(nm); };
        const size_t pv = at("v"), pid = at("id"), pq = at("orient"), pw = at("w"), pcd = at("Cd"),
                     pash = at("ash"), pstuck = at("stuck");
        size_t pf[4];
        for (int k = 0; k < 4; ++k) pf[k] = at(FLOAT_ATTRS[k]);
        const float *vx = p.vx.data(), *vy = p.vy.data(), *vz = p.vz.data();
        const uint32_t *id = p.id.data();
        const uint8_t *st = p.state.data();
        const uint8_t ash_bit = p.ash_bit, stuck_bit = p.stuck_bit;
        const float *fsrc[4] = {p.age.data(), p.life.data(), p.pscale.data(), p.temperature.data()};
        const float *qx = p.qx.data(), *qy = p.qy.data(), *qz = p.qz.data(), *qw = p.qw.data();
        const float *wx = p.wx.data(), *wy = p.wy.data(), *wz = p.wz.data(), *cd = p.cd.data();
        using Range = tree::LeafManager<points::PointDataTree>::LeafRange;
        tbb::parallel_for(leaves.leafRange(), [&](const Range &r) {
            for (auto leaf = r.begin(); leaf; ++leaf) {
                const auto *il = itree.probeConstLeaf(leaf->origin());
                if (!il) continue;
                const auto &ix = il->indices();
                fill<Vec3f>(*leaf, pv, ix, [&](Index64 i) { return Vec3f(vx[i], vy[i], vz[i]); });
                // the u32 id as its int32 bit pattern
                fill<int32_t>(*leaf, pid, ix, [&](Index64 i) { return int32_t(id[i]); });
                for (int k = 0; k < 4; ++k) {
                    const float *src = fsrc[k];
                    fill<float>(*leaf, pf[k], ix, [&](Index64 i) { return src[i]; });
                }
                if (has_spin) {
                    fill<math::Quats>(*leaf, pq, ix, [&](Index64 i) { return math::Quats(qx[i], qy[i], qz[i], qw[i]); });
                    fill<Vec3f>(*leaf, pw, ix, [&](Index64 i) { return Vec3f(wx[i], wy[i], wz[i]); });
                }
                if (has_cd)
                    fill<Vec3f>(*leaf, pcd, ix, [&](Index64 i) { return Vec3f(cd[3 * i], cd[3 * i + 1], cd[3 * i + 2]); });
                if (has_state) {
                    fill<int32_t>(*leaf, pash, ix, [&](Index64 i) { return int32_t((st[i] & ash_bit) != 0); });
                    fill<int32_t>(*leaf, pstuck, ix, [&](Index64 i) { return int32_t((st[i] & stuck_bit) != 0); });
                }
            }
        });
    }
}

void writer_add_points(VdbWriter &w, rust::Str name_, double voxel_size, const PointsIn &p, bool reference) {
    std::string name = s(name_);
    guarded("points grid '" + name + "'", [&] {
        size_t n = p.px.size();
        if (p.py.size() != n || p.pz.size() != n || p.vx.size() != n || p.vy.size() != n ||
            p.vz.size() != n || p.id.size() != n || p.age.size() != n || p.life.size() != n ||
            p.pscale.size() != n || p.temperature.size() != n)
            throw std::runtime_error("invalid: points grid '" + name + "': attribute lengths differ");
        const bool has_spin = !p.qx.empty(), has_cd = !p.cd.empty(), has_state = !p.state.empty();
        for (const auto *c : {&p.qx, &p.qy, &p.qz, &p.qw, &p.wx, &p.wy, &p.wz})
            if (c->size() != (has_spin ? n : 0))
                throw std::runtime_error("invalid: points grid '" + name + "': ember attribute lengths differ");
        if ((has_state && p.state.size() != n) || (has_cd && p.cd.size() != 3 * n))
            throw std::runtime_error("invalid: points grid '" + name + "': ember attribute lengths differ");
        if (!(voxel_size > 0.0) || !std::isfinite(voxel_size))
            throw std::runtime_error("invalid: points grid '" + name + "': voxel size must be > 0");
        const ColumnPositions pos{p.px.data(), p.py.data(), p.pz.data(), n};
        math::Transform::Ptr xf = math::Transform::createLinearTransform(voxel_size);
        auto index = tools::createPointIndexGrid<tools::PointIndexGrid>(pos, *xf);
        auto g = points::createPointDataGrid<points::NullCodec, points::PointDataGrid>(*index, pos, *xf);
        auto &tree = g->tree();
        const auto &itree = index->tree();
        if (reference) populate_reference(tree, itree, p);
        else populate_fused(tree, itree, p);
        g->setName(name);
        w.impl->grids.push_back(g);
    });
}

// Every position the descriptor's name map holds must name one of its types and one of the
// leaf's arrays: OpenVDB reads the map as stored, and `Descriptor::type(pos)` (valueType) of a
// position past its types is an assertion abort in its build (a read past the vector without
// one).
static void check_descriptor(const points::AttributeSet &set, const std::string &path, const std::string &grid) {
    const auto &desc = set.descriptor();
    for (const auto &kv : desc.map())
        if (kv.second >= desc.size() || kv.second >= set.size())
            throw std::runtime_error("invalid: " + path + ": grid '" + grid + "': its attribute descriptor puts '" +
                                     kv.first + "' at position " + std::to_string(kv.second) + " of " +
                                     std::to_string(std::min(desc.size(), set.size())) + " attributes (corrupt)");
}

// A column that keeps nothing: it folds every value it is given into one word, so the reads
// that fill a real column all happen (the isolated reader's validation: the extraction without
// its copy of the points).
struct Fold {
    uint64_t *acc;
    bool any = false;
    void push_back(float v) {
        uint32_t b;
        std::memcpy(&b, &v, 4);
        add(b);
    }
    void push_back(int32_t v) { add(uint32_t(v)); }
    void push_back(const rust::String &v) { add(v.size()); }
    bool empty() const { return !any; }

  private:
    void add(uint64_t b) {
        any = true;
        *acc += b;
    }
};

struct PointsFold {
    uint64_t acc = 0;
    Fold px{&acc}, py{&acc}, pz{&acc}, vx{&acc}, vy{&acc}, vz{&acc}, temperature{&acc}, age{&acc}, life{&acc},
        pscale{&acc}, id{&acc}, orient{&acc}, w{&acc}, ash{&acc}, stuck{&acc}, cd{&acc}, attributes{&acc},
        attribute_types{&acc};
};

// The extraction into `out`: a PointsC (the points) or a PointsFold (the same reads, nothing kept).
template <typename Out>
static void points_into(const points::PointDataGrid &pg, const std::string &path, const std::string &grid,
                        Out &out) {
    const auto &xf = pg.transform();
    for (auto leaf = pg.constTree().cbeginLeaf(); leaf; ++leaf) {
        check_descriptor(leaf->attributeSet(), path, grid);
        const auto &desc = leaf->attributeSet().descriptor();
        auto pos_of = [&](const char *nm) { return desc.find(nm); };
        auto type_is = [&](size_t i, const char *t) { return desc.valueType(i) == t; };
        size_t pi = pos_of("P");
        if (pi == points::AttributeSet::INVALID_POS)
            throw std::runtime_error("invalid: " + path + ": grid '" + grid + "' has no P attribute");
        points::AttributeHandle<Vec3f> ph(leaf->constAttributeArray(pi));
        std::unique_ptr<points::AttributeHandle<Vec3f>> vh;
        size_t vi = pos_of("v");
        if (vi != points::AttributeSet::INVALID_POS) {
            if (!type_is(vi, "vec3s"))
                throw std::runtime_error("notsupported: " + path + ": grid '" + grid + "': attribute v has type " + desc.valueType(vi));
            vh.reset(new points::AttributeHandle<Vec3f>(leaf->constAttributeArray(vi)));
        }
        if (out.attributes.empty())
            for (const auto &kv : desc.map()) {
                out.attributes.push_back(rust::String(kv.first));
                out.attribute_types.push_back(rust::String(desc.valueType(kv.second)));
            }
        std::unique_ptr<points::AttributeHandle<int32_t>> id32;
        std::unique_ptr<points::AttributeHandle<int64_t>> id64;
        // the id: `id`, else `flake_id`
        const char *id_name = "id";
        size_t ii = pos_of("id");
        if (ii == points::AttributeSet::INVALID_POS) {
            id_name = "flake_id";
            ii = pos_of("flake_id");
        }
        if (ii != points::AttributeSet::INVALID_POS) {
            if (type_is(ii, "int32")) id32.reset(new points::AttributeHandle<int32_t>(leaf->constAttributeArray(ii)));
            else if (type_is(ii, "int64")) id64.reset(new points::AttributeHandle<int64_t>(leaf->constAttributeArray(ii)));
            else throw std::runtime_error("notsupported: " + path + ": grid '" + grid + "': attribute " + id_name + " has type " + desc.valueType(ii));
        }
        std::unique_ptr<points::AttributeHandle<float>> fh[4];
        for (int k = 0; k < 4; ++k) {
            size_t ai = pos_of(FLOAT_ATTRS[k]);
            if (ai == points::AttributeSet::INVALID_POS) continue;
            if (!type_is(ai, "float"))
                throw std::runtime_error("notsupported: " + path + ": grid '" + grid + "': attribute " + FLOAT_ATTRS[k] + " has type " + desc.valueType(ai));
            fh[k].reset(new points::AttributeHandle<float>(leaf->constAttributeArray(ai)));
        }
        decltype(&out.age) fouts[4] = {&out.age, &out.life, &out.pscale, &out.temperature};
        // ember attributes: present in every leaf of a grid we wrote (one descriptor)
        std::unique_ptr<points::AttributeHandle<math::Quats>> qh;
        std::unique_ptr<points::AttributeHandle<Vec3f>> wh;
        std::unique_ptr<points::AttributeHandle<int32_t>> ah, sh;
        size_t qi = pos_of("orient");
        if (qi != points::AttributeSet::INVALID_POS) {
            if (!type_is(qi, "quats"))
                throw std::runtime_error("notsupported: " + path + ": grid '" + grid + "': attribute orient has type " + desc.valueType(qi));
            qh.reset(new points::AttributeHandle<math::Quats>(leaf->constAttributeArray(qi)));
        }
        std::unique_ptr<points::AttributeHandle<Vec3f>> ch;
        size_t ci = pos_of("Cd");
        if (ci != points::AttributeSet::INVALID_POS && type_is(ci, "vec3s"))
            ch.reset(new points::AttributeHandle<Vec3f>(leaf->constAttributeArray(ci)));
        size_t wi = pos_of("w");
        if (wi != points::AttributeSet::INVALID_POS) {
            if (!type_is(wi, "vec3s"))
                throw std::runtime_error("notsupported: " + path + ": grid '" + grid + "': attribute w has type " + desc.valueType(wi));
            wh.reset(new points::AttributeHandle<Vec3f>(leaf->constAttributeArray(wi)));
        }
        for (auto [nm, h] : {std::pair<const char *, std::unique_ptr<points::AttributeHandle<int32_t>> *>{"ash", &ah}, {"stuck", &sh}}) {
            size_t ai = pos_of(nm);
            if (ai == points::AttributeSet::INVALID_POS) continue;
            if (!type_is(ai, "int32"))
                throw std::runtime_error(std::string("notsupported: ") + path + ": grid '" + grid + "': attribute " + nm + " has type " + desc.valueType(ai));
            h->reset(new points::AttributeHandle<int32_t>(leaf->constAttributeArray(ai)));
        }
        // The point indices the voxels' offsets reach must be in every attribute array: a
        // corrupt offset or array size would make AttributeHandle::get read past the array
        // (an assertion abort in OpenVDB's headers, a wild read without them).
        Index reach = 0;
        for (Index k = 0; k < points::PointDataTree::LeafNodeType::SIZE; ++k)
            reach = std::max(reach, Index(leaf->getValue(k)));
        auto holds = [&](const auto *h, const char *nm) {
            if (!h || h->isUniform() || Index(h->size()) >= reach) return;
            const Coord o = leaf->origin();
            throw std::runtime_error("invalid: " + path + ": grid '" + grid + "': the leaf at (" +
                                     std::to_string(o.x()) + ", " + std::to_string(o.y()) + ", " +
                                     std::to_string(o.z()) + ") indexes " + std::to_string(reach) +
                                     " points but its attribute " + nm + " holds " +
                                     std::to_string(h->size()) + " (corrupt)");
        };
        holds(&ph, "P");
        holds(vh.get(), "v");
        holds(id32.get(), id_name);
        holds(id64.get(), id_name);
        for (int k = 0; k < 4; ++k) holds(fh[k].get(), FLOAT_ATTRS[k]);
        holds(qh.get(), "orient");
        holds(wh.get(), "w");
        holds(ch.get(), "Cd");
        holds(ah.get(), "ash");
        holds(sh.get(), "stuck");
        for (auto it = leaf->beginIndexOn(); it; ++it) {
            Index i = *it;
            Vec3d ip = it.getCoord().asVec3d() + Vec3d(ph.get(i));
            Vec3d wp = xf.indexToWorld(ip);
            out.px.push_back(float(wp[0]));
            out.py.push_back(float(wp[1]));
            out.pz.push_back(float(wp[2]));
            Vec3f v = vh ? vh->get(i) : Vec3f(0.0f);
            out.vx.push_back(v[0]);
            out.vy.push_back(v[1]);
            out.vz.push_back(v[2]);
            out.id.push_back(id32 ? id32->get(i) : id64 ? int32_t(id64->get(i)) : 0);
            for (int k = 0; k < 4; ++k) fouts[k]->push_back(fh[k] ? fh[k]->get(i) : 0.0f);
            if (qh) {
                math::Quats q = qh->get(i);
                for (int c = 0; c < 4; ++c) out.orient.push_back(q[c]);
            }
            if (wh) {
                Vec3f w = wh->get(i);
                for (int c = 0; c < 3; ++c) out.w.push_back(w[c]);
            }
            if (ch) {
                Vec3f c = ch->get(i);
                for (int k = 0; k < 3; ++k) out.cd.push_back(c[k]);
            }
            if (ah) out.ash.push_back(ah->get(i));
            if (sh) out.stuck.push_back(sh->get(i));
        }
    }
}

PointsC points_of(const points::PointDataGrid &pg, const std::string &path, const std::string &grid) {
    PointsC out;
    points_into(pg, path, grid, out);
    return out;
}

uint64_t check_points(const points::PointDataGrid &pg, const std::string &path, const std::string &grid) {
    PointsFold fold;
    points_into(pg, path, grid, fold);
    return fold.acc;
}

PointsC read_points_grid(VdbFile &vf, rust::Str grid_) {
    auto &f = *vf.impl;
    std::string grid = s(grid_);
    return guarded(f.path + ": grid '" + grid + "'", [&] {
        find_meta(f, grid);
        auto pg = gridPtrCast<points::PointDataGrid>(f.file.readGrid(grid));
        if (!pg)
            throw std::runtime_error("notsupported: " + f.path + ": grid '" + grid +
                                     "' is not a PointDataGrid");
        return points_of(*pg, f.path, grid);
    });
}

} // namespace ffvdb

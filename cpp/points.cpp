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

namespace ffvdb {

using namespace openvdb;

template <typename T, typename Src>
static void populate(points::PointDataTree &tree, const tools::PointIndexTree &index,
                     const std::string &name, const Src &src) {
    std::vector<T> v(src.begin(), src.end());
    points::appendAttribute<T>(tree, name);
    points::PointAttributeVector<T> wrap(v);
    points::populateAttribute<points::PointDataTree, tools::PointIndexTree,
                              points::PointAttributeVector<T>>(tree, index, name, wrap);
}

void writer_add_points(VdbWriter &w, rust::Str name_, double voxel_size, const PointsC &p) {
    std::string name = s(name_);
    guarded("points grid '" + name + "'", [&] {
        size_t n = p.px.size();
        if (p.py.size() != n || p.pz.size() != n || p.vx.size() != n || p.vy.size() != n ||
            p.vz.size() != n || p.id.size() != n || p.age.size() != n || p.life.size() != n ||
            p.pscale.size() != n || p.temperature.size() != n)
            throw std::runtime_error("invalid: points grid '" + name + "': attribute lengths differ");
        if ((!p.orient.empty() && p.orient.size() != 4 * n) || (!p.w.empty() && p.w.size() != 3 * n) ||
            (!p.ash.empty() && p.ash.size() != n) || (!p.stuck.empty() && p.stuck.size() != n) ||
            (!p.cd.empty() && p.cd.size() != 3 * n))
            throw std::runtime_error("invalid: points grid '" + name + "': ember attribute lengths differ");
        if (!(voxel_size > 0.0) || !std::isfinite(voxel_size))
            throw std::runtime_error("invalid: points grid '" + name + "': voxel size must be > 0");
        std::vector<Vec3f> pos(n), vel(n);
        for (size_t i = 0; i < n; ++i) {
            pos[i] = Vec3f(p.px[i], p.py[i], p.pz[i]);
            vel[i] = Vec3f(p.vx[i], p.vy[i], p.vz[i]);
        }
        points::PointAttributeVector<Vec3f> pw(pos);
        math::Transform::Ptr xf = math::Transform::createLinearTransform(voxel_size);
        auto index = tools::createPointIndexGrid<tools::PointIndexGrid>(pw, *xf);
        auto g = points::createPointDataGrid<points::NullCodec, points::PointDataGrid>(*index, pw, *xf);
        auto &tree = g->tree();
        const auto &itree = index->tree();
        {
            points::appendAttribute<Vec3f>(tree, "v");
            points::PointAttributeVector<Vec3f> vw(vel);
            points::populateAttribute<points::PointDataTree, tools::PointIndexTree,
                                      points::PointAttributeVector<Vec3f>>(tree, itree, "v", vw);
        }
        populate<int32_t>(tree, itree, "id", p.id);
        populate<float>(tree, itree, "age", p.age);
        populate<float>(tree, itree, "life", p.life);
        populate<float>(tree, itree, "pscale", p.pscale);
        populate<float>(tree, itree, "temperature", p.temperature);
        if (!p.orient.empty()) {
            std::vector<math::Quats> q(n);
            for (size_t i = 0; i < n; ++i)
                q[i] = math::Quats(p.orient[4 * i], p.orient[4 * i + 1], p.orient[4 * i + 2], p.orient[4 * i + 3]);
            populate<math::Quats>(tree, itree, "orient", q);
        }
        if (!p.w.empty()) {
            std::vector<Vec3f> wv(n);
            for (size_t i = 0; i < n; ++i) wv[i] = Vec3f(p.w[3 * i], p.w[3 * i + 1], p.w[3 * i + 2]);
            populate<Vec3f>(tree, itree, "w", wv);
        }
        if (!p.cd.empty()) {
            std::vector<Vec3f> cv(n);
            for (size_t i = 0; i < n; ++i) cv[i] = Vec3f(p.cd[3 * i], p.cd[3 * i + 1], p.cd[3 * i + 2]);
            populate<Vec3f>(tree, itree, "Cd", cv);
        }
        if (!p.ash.empty()) populate<int32_t>(tree, itree, "ash", p.ash);
        if (!p.stuck.empty()) populate<int32_t>(tree, itree, "stuck", p.stuck);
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

PointsC points_of(const points::PointDataGrid &pg, const std::string &path, const std::string &grid) {
    PointsC out;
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
        const char *fnames[4] = {"age", "life", "pscale", "temperature"};
        std::unique_ptr<points::AttributeHandle<float>> fh[4];
        for (int k = 0; k < 4; ++k) {
            size_t ai = pos_of(fnames[k]);
            if (ai == points::AttributeSet::INVALID_POS) continue;
            if (!type_is(ai, "float"))
                throw std::runtime_error("notsupported: " + path + ": grid '" + grid + "': attribute " + fnames[k] + " has type " + desc.valueType(ai));
            fh[k].reset(new points::AttributeHandle<float>(leaf->constAttributeArray(ai)));
        }
        rust::Vec<float> *fouts[4] = {&out.age, &out.life, &out.pscale, &out.temperature};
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
        for (int k = 0; k < 4; ++k) holds(fh[k].get(), fnames[k]);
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
    return out;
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

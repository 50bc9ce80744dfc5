// Writing float / vec3 grids built from dense x-fastest arrays, and the file itself.
#include "common.h"
#include <openvdb/tools/Dense.h>
#include <cerrno>
#include <cstring>
#include <unistd.h>
#include <openvdb/tools/Prune.h>
#include <openvdb/tools/SignedFloodFill.h>

namespace ffvdb {

using namespace openvdb;

VdbWriter::VdbWriter() = default;
VdbWriter::~VdbWriter() = default;

std::unique_ptr<VdbWriter> new_writer() {
    init_once();
    auto w = std::make_unique<VdbWriter>();
    w->impl = std::make_unique<VdbWriter::Impl>();
    return w;
}

static void put_meta(MetaMap &m, rust::Slice<const MetaIn> meta) {
    for (const auto &e : meta) {
        std::string k(e.key.data(), e.key.size());
        switch (e.kind) {
        case 0: m.insertMeta(k, StringMetadata(std::string(e.s.data(), e.s.size()))); break;
        case 1: m.insertMeta(k, DoubleMetadata(e.f)); break;
        case 2: m.insertMeta(k, Int64Metadata(e.i)); break;
        default: throw std::runtime_error("invalid: metadata '" + k + "': unknown kind");
        }
    }
}

static void finish_grid(GridBase &g, rust::Str name, rust::Str grid_class, bool half,
                        rust::Slice<const double> transform, rust::Slice<const MetaIn> meta) {
    g.setName(s(name));
    std::string cls = s(grid_class);
    GridClass gc = GridBase::stringToGridClass(cls);
    if (gc == GRID_UNKNOWN && !cls.empty() && cls != "unknown")
        throw std::runtime_error("invalid: grid '" + s(name) + "': unknown grid class '" + cls + "'");
    g.setGridClass(gc);
    g.setSaveFloatAsHalf(half);
    g.setTransform(to_transform(transform));
    put_meta(g, meta);
}

void writer_add_float(VdbWriter &w, rust::Str name, rust::Slice<const int32_t> bbox,
                      rust::Slice<const float> values, rust::Str grid_class, bool half,
                      rust::Slice<const double> transform, float tolerance,
                      rust::Slice<const MetaIn> meta) {
    guarded("grid '" + s(name) + "'", [&] {
        CoordBBox bb = to_bbox(bbox);
        if (bbox_len(bb) != values.size()) throw std::runtime_error("invalid: grid '" + s(name) + "': value count does not match the box");
        FloatGrid::Ptr g = FloatGrid::create(0.0f);
        tools::Dense<float, tools::LayoutXYZ> dense(bb, const_cast<float *>(values.data()));
        tools::copyFromDense(dense, g->tree(), tolerance);
        finish_grid(*g, name, grid_class, half, transform, meta);
        w.impl->grids.push_back(g);
    });
}

void writer_add_vec3(VdbWriter &w, rust::Str name, rust::Slice<const int32_t> bbox,
                     rust::Slice<const float> x, rust::Slice<const float> y,
                     rust::Slice<const float> z, rust::Str grid_class, rust::Str vector_type,
                     bool half, rust::Slice<const double> transform, float tolerance,
                     rust::Slice<const MetaIn> meta) {
    guarded("grid '" + s(name) + "'", [&] {
        CoordBBox bb = to_bbox(bbox);
        size_t n = bbox_len(bb);
        if (n != x.size() || n != y.size() || n != z.size())
            throw std::runtime_error("invalid: grid '" + s(name) + "': value count does not match the box");
        std::vector<Vec3f> tmp(n);
        for (size_t i = 0; i < n; ++i) tmp[i] = Vec3f(x[i], y[i], z[i]);
        Vec3SGrid::Ptr g = Vec3SGrid::create(Vec3f(0.0f));
        tools::Dense<Vec3f, tools::LayoutXYZ> dense(bb, tmp.data());
        tools::copyFromDense(dense, g->tree(), Vec3f(tolerance));
        std::string vt = s(vector_type);
        if (!vt.empty()) g->setVectorType(GridBase::stringToVecType(vt));
        finish_grid(*g, name, grid_class, half, transform, meta);
        w.impl->grids.push_back(g);
    });
}

void writer_add_level_set(VdbWriter &w, rust::Str name, rust::Slice<const int32_t> bbox,
                          rust::Slice<const float> values, float half_width,
                          rust::Slice<const double> transform) {
    guarded("grid '" + s(name) + "'", [&] {
        CoordBBox bb = to_bbox(bbox);
        if (bbox_len(bb) != values.size()) throw std::runtime_error("invalid: grid '" + s(name) + "': value count does not match the box");
        if (!(half_width > 0.0f)) throw std::runtime_error("invalid: grid '" + s(name) + "': half width must be > 0");
        // background = +width: voxels at +width (outside the band) become inactive
        FloatGrid::Ptr g = FloatGrid::create(half_width);
        tools::Dense<float, tools::LayoutXYZ> dense(bb, const_cast<float *>(values.data()));
        tools::copyFromDense(dense, g->tree(), 0.0f);
        // voxels deep inside (at -width) are inactive too; then the sign is flood-filled into the
        // inactive interior and uniform nodes are pruned to tiles
        for (auto it = g->tree().beginValueOn(); it; ++it)
            if (*it <= -half_width) it.setValueOff();
        tools::signedFloodFill(g->tree());
        tools::pruneLevelSet(g->tree());
        finish_grid(*g, name, "level set", false, transform, rust::Slice<const MetaIn>());
        w.impl->grids.push_back(g);
    });
}

namespace {
// Archive::write(std::ostream&, …, seekable, …) is what io::File::write runs on its ofstream;
// it is protected, so a subclass exposes it for our own stream. The bytes are the ones io::File
// would write (grid offsets included), except the random UUID, which the Rust side replaces
// with one derived from the content.
struct StreamArchive : public io::Archive {
    void encode(std::ostream &os, const GridCPtrVec &grids, const MetaMap &meta) const {
        this->write(os, grids, /*seekable=*/true, meta);
    }
};

// A seekable output buffer onto a file descriptor the caller opened (the temporary file of an
// atomic write): the archive's bytes go to the file in 1 MiB writes at their offsets (pwrite),
// and the archive's seeks back to patch a grid's offsets rewrite them in place. The file never
// sits in memory whole (34 MB for a frame of 1M VDB points, held with the grid at the writer's
// peak when it was encoded into a string first). A failed write is kept (its errno) and the
// rest discarded, so OpenVDB finishes its pass and `finish` reports the first error.
class FdOut : public std::streambuf {
  public:
    explicit FdOut(int fd) : fd_(fd), buf_(size_t(1) << 20) {}
    // The file's length, after the last bytes went out; the first write error as
    // "io: <what> [errno N]".
    uint64_t finish(const std::string &what) {
        flush();
        if (err_) throw std::runtime_error("io: " + what + " [errno " + std::to_string(err_) + "]");
        return end_;
    }

  protected:
    std::streamsize xsputn(const char *p, std::streamsize n) override {
        size_t k = size_t(n);
        while (k > 0) {
            if (used_ == buf_.size()) flush();
            const size_t m = std::min(k, buf_.size() - used_);
            std::memcpy(buf_.data() + used_, p, m);
            used_ += m;
            p += m;
            k -= m;
        }
        return n;
    }
    int_type overflow(int_type c) override {
        if (!traits_type::eq_int_type(c, traits_type::eof())) {
            const char ch = traits_type::to_char_type(c);
            xsputn(&ch, 1);
        }
        return traits_type::not_eof(c);
    }
    int sync() override {
        flush();
        return 0;
    }
    pos_type seekoff(off_type off, std::ios_base::seekdir dir, std::ios_base::openmode which) override {
        if (!(which & std::ios_base::out)) return pos_type(off_type(-1));
        const uint64_t here = at_ + used_, extent = std::max(end_, here);
        // tellp: where the next byte goes, nothing written yet
        if (dir == std::ios_base::cur && off == 0) return pos_type(off_type(here));
        const off_type base = dir == std::ios_base::beg ? 0 : dir == std::ios_base::cur ? off_type(here) : off_type(extent);
        const off_type to = base + off;
        if (to < 0 || uint64_t(to) > extent) return pos_type(off_type(-1));
        flush();
        at_ = uint64_t(to);
        return pos_type(to);
    }
    pos_type seekpos(pos_type to, std::ios_base::openmode which) override {
        return seekoff(off_type(to), std::ios_base::beg, which);
    }

  private:
    int fd_;
    std::vector<char> buf_;
    uint64_t at_ = 0;  // the file offset of buf_[0]
    size_t used_ = 0;  // bytes in buf_
    uint64_t end_ = 0; // the file's length so far
    int err_ = 0;      // the first write's errno, 0 while none failed

    void flush() {
        const char *p = buf_.data();
        size_t k = used_;
        uint64_t o = at_;
        while (k > 0 && err_ == 0) {
            const ssize_t r = ::pwrite(fd_, p, k, off_t(o));
            if (r < 0) {
                if (errno == EINTR) continue;
                err_ = errno;
            } else if (r == 0) {
                err_ = EIO;
            } else {
                p += r;
                k -= size_t(r);
                o += uint64_t(r);
            }
        }
        at_ += used_;
        used_ = 0;
        end_ = std::max(end_, at_);
    }
};
} // namespace

uint64_t writer_encode_fd(VdbWriter &w, rust::Str display_name, rust::Slice<const MetaIn> file_meta, int32_t fd) {
    FdOut buf(fd);
    try {
        guarded(s(display_name), [&] {
            StreamArchive archive;
            // OpenVDB skips zip for fog volumes; blosc is used for every grid.
            uint32_t comp = io::COMPRESS_ACTIVE_MASK;
            if (io::Archive::hasBloscCompression()) comp |= io::COMPRESS_BLOSC;
            else comp |= io::COMPRESS_ZIP;
            archive.setCompression(comp);
            MetaMap m;
            put_meta(m, file_meta);
            std::ostream os(&buf);
            GridCPtrVec grids(w.impl->grids.begin(), w.impl->grids.end());
            archive.encode(os, grids, m);
            os.flush();
            if (!os) throw std::runtime_error("invalid: encoding the file failed (stream error)");
        });
    } catch (...) {
        // a failed write first (what went wrong), then OpenVDB's own error
        buf.finish("writing the file");
        throw;
    }
    // the write error, tagged for the Rust side's io error (not through `guarded`, which tags
    // everything else invalid)
    return buf.finish("writing the file");
}

} // namespace ffvdb

namespace ffvdb {

namespace {
// The decoder's test cases in one tree of value type V (`mk(a)` builds a value from a float;
// distinct floats give distinct values). Background `bg`; leaves near the origin whose inactive
// voxels hold each encoding OpenVDB's writer picks (background only, minus background, one other
// value, background and minus background, background and another, two others, three or more),
// an all-active leaf, a leaf with no active voxel, special floats among the active values; tiles
// of both internal levels and of the root, active and inactive; a second upper node at negative
// coordinates.
template <typename GridT, typename Mk> typename GridT::Ptr decoder_case_grid(const Mk &mk) {
    using V = typename GridT::ValueType;
    const V bg = mk(-2.5f);
    typename GridT::Ptr g = GridT::create(bg);
    auto &t = g->tree();
    auto acc = g->getAccessor();
    const float special[] = {std::numeric_limits<float>::quiet_NaN(), -0.0f, 1e-40f,
                             std::numeric_limits<float>::infinity(), -3.0e38f};
    // leaf k at (8k, 0, 0) for k = 0..8 (lower node at the origin), inactive values by pattern
    for (int k = 0; k < 9; ++k) {
        const Coord o(8 * k, 0, 0);
        for (int i = 0; i < 512; ++i) {
            const Coord c = o + Coord(i >> 6, (i >> 3) & 7, i & 7);
            const bool on = k == 7 || (k != 8 && (i * 7 + k) % 3 == 0);
            V inactive = bg;
            switch (k) {
            case 0: inactive = bg; break;
            case 1: inactive = math::negative(bg); break;
            case 2: inactive = mk(7.0f); break;
            case 3: inactive = i % 2 ? bg : math::negative(bg); break;
            case 4: inactive = i % 2 ? bg : mk(9.0f); break;
            case 5: inactive = i % 2 ? mk(5.0f) : mk(6.0f); break;
            case 6: inactive = mk(float(i % 5)); break;
            case 8: inactive = mk(4.0f + float(i % 2)); break;
            default: break;
            }
            if (on)
                acc.setValueOn(c, i < 5 ? mk(special[i]) : mk(float(i) * 0.25f + float(k)));
            else
                acc.setValueOff(c, inactive);
        }
    }
    // a leaf in another upper node (negative coordinates), a leaf inside lower node 2 of the
    // origin's upper node
    acc.setValueOn(Coord(-8, -8, -8), mk(1.5f));
    acc.setValueOn(Coord(-1, -3, -5), mk(-1.25f));
    acc.setValueOn(Coord(130, 1, 2), mk(2.75f));
    // a second lower node in the first word of the upper node's child mask (slot 1: z 128..255),
    // with a tile of its own
    acc.setValueOn(Coord(1, 2, 130), mk(0.75f));
    // tiles: lower level (8^3), upper level (128^3), root (4096^3), active and inactive
    t.addTile(1, Coord(80, 0, 0), mk(3.25f), true);
    t.addTile(1, Coord(88, 0, 0), mk(-7.5f), false);
    t.addTile(1, Coord(0, 8, 0), mk(8.5f), true);
    t.addTile(1, Coord(0, 0, 136), mk(15.5f), true);
    t.addTile(2, Coord(256, 0, 0), mk(11.0f), true);
    t.addTile(2, Coord(0, 128, 0), mk(12.0f), false);
    t.addTile(3, Coord(4096, 0, 0), mk(13.0f), true);
    t.addTile(3, Coord(0, -4096, 0), mk(14.0f), false);
    return g;
}
} // namespace

void write_decoder_cases(rust::Str path_, uint32_t compression, bool half) {
    const std::string path = s(path_);
    guarded(path, [&] {
        init_once();
        auto sg = decoder_case_grid<FloatGrid>([](float a) { return a; });
        sg->setName("s");
        auto vg = decoder_case_grid<Vec3SGrid>([](float a) { return Vec3f(a, -a, 0.5f * a); });
        vg->setName("v");
        sg->setSaveFloatAsHalf(half);
        vg->setSaveFloatAsHalf(half);
        io::File f(path);
        f.setCompression(compression);
        f.write(GridPtrVec{sg, vg});
        f.close();
    });
}

} // namespace ffvdb

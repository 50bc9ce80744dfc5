// The isolated reader. OpenVDB 10's reader is not memory-safe on corrupt input (bloscFromStream
// reads an uncompressed chunk of the *stored* size into a buffer of the *expected* size before
// comparing the two, corrupting the heap), so untrusted files are parsed only in a separate
// process: a long-lived reader forked from this one at first use (the "server" below). It opens
// the file, lists its grids, decodes the grids a frame needs and fills the dense frame arrays
// straight into a shared memory file (memfd) that the parent created before the fork; the parent
// copies the arrays into the frame with memcpy from its own read-only mapping of that file (made
// once, kept across frames) and never parses the file itself. A reader that
// errors, crashes or times out makes the file Invalid; it is killed and a fresh one is forked for
// the next file. The parent side (the "client") is called only under the Rust-side mutex
// (src/vdb/isolation.rs), and `sandbox_start` only while no thread is inside OpenVDB (the fork
// holds the OpenVDB lock exclusively).
//
// Wire format (a Unix stream socket): every message is u32 length + payload, little endian
// (this machine's order: both ends are this binary). Requests start with an op byte
// (O open, R read, S stats, V validate all grids, T test fault); replies with a status byte
// (0 ok + payload, 1 error + tagged message, 3 the header pass refused the file + tagged message,
// 'g' + u32 k: grid k of a read is in the slot).
#include "common.h"
#include "points.h"
#include <fcntl.h>
#include <malloc.h>
#include <poll.h>
#include <signal.h>
#include <sys/mman.h>
#include <sys/prctl.h>
#include <sys/resource.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/types.h>
#include <sys/wait.h>
#include <tbb/global_control.h>
#include <tbb/parallel_for.h>
#include <unistd.h>
#include <cerrno>
#include <chrono>
#include <cmath>
#include <cstring>
#include <limits>

namespace ffvdb {

using namespace openvdb;

namespace {

constexpr uint32_t MAX_MSG = 64u << 20; // replies carry grid metadata, never voxels

// ---- message encoding (bounds-checked decoding: the parent does not trust what it reads)

struct Out {
    std::string b;
    template <typename T> void put(T v) { b.append(reinterpret_cast<const char *>(&v), sizeof v); }
    void u8(uint8_t v) { put(v); }
    void u32(uint32_t v) { put(v); }
    void u64(uint64_t v) { put(v); }
    void i32(int32_t v) { put(v); }
    void i64(int64_t v) { put(v); }
    void f64(double v) { put(v); }
    void str(const std::string &s) {
        u32(uint32_t(s.size()));
        b += s;
    }
};

struct In {
    const char *p, *e;
    explicit In(const std::string &s) : p(s.data()), e(s.data() + s.size()) {}
    [[noreturn]] static void bad() {
        throw std::runtime_error("invalid: malformed message from the isolated OpenVDB reader");
    }
    template <typename T> T get() {
        if (size_t(e - p) < sizeof(T)) bad();
        T v;
        std::memcpy(&v, p, sizeof v);
        p += sizeof v;
        return v;
    }
    uint8_t u8() { return get<uint8_t>(); }
    uint32_t u32() { return get<uint32_t>(); }
    uint64_t u64() { return get<uint64_t>(); }
    int32_t i32() { return get<int32_t>(); }
    int64_t i64() { return get<int64_t>(); }
    double f64() { return get<double>(); }
    std::string str() {
        uint32_t n = u32();
        if (size_t(e - p) < n) bad();
        std::string s(p, n);
        p += n;
        return s;
    }
    // a count of items of at least `min_bytes` each: no more than the bytes left
    uint32_t count(size_t min_bytes) {
        uint32_t n = u32();
        if (uint64_t(n) * min_bytes > uint64_t(e - p)) bad();
        return n;
    }
};

bool write_all(int fd, const char *p, size_t n) {
    while (n > 0) {
        ssize_t w = send(fd, p, n, MSG_NOSIGNAL);
        if (w < 0 && errno == EINTR) continue;
        if (w <= 0) return false;
        p += w;
        n -= size_t(w);
    }
    return true;
}

bool send_msg(int fd, const std::string &m) {
    uint32_t n = uint32_t(m.size());
    return write_all(fd, reinterpret_cast<const char *>(&n), 4) && write_all(fd, m.data(), m.size());
}

// ---- the server (runs in the forked process; never returns)

bool read_all_blocking(int fd, char *p, size_t n) {
    while (n > 0) {
        ssize_t r = read(fd, p, n);
        if (r < 0 && errno == EINTR) continue;
        if (r <= 0) return false;
        p += r;
        n -= size_t(r);
    }
    return true;
}

struct Server {
    int sock = -1, memfd = -1;
    char *map = nullptr;
    size_t map_len = 0;
    uint64_t allowance = 0; // address space the reader may add per request (RLIMIT_AS)
    std::unique_ptr<io::File> file;
    GridPtrVecPtr meta;
    std::string path;
    // the open file's mapping and the header pass's plans of its grids (the direct decoder)
    FileMap fmap;
    rust::Vec<GridPlanC> plans;
};

uint64_t vm_size() {
    // /proc/self/statm: total program size in pages
    int fd = open("/proc/self/statm", O_RDONLY | O_CLOEXEC);
    if (fd < 0) return 0;
    char buf[128];
    ssize_t n = read(fd, buf, sizeof buf - 1);
    close(fd);
    if (n <= 0) return 0;
    buf[n] = 0;
    return uint64_t(std::strtoull(buf, nullptr, 10)) * uint64_t(sysconf(_SC_PAGESIZE));
}

// Per request: cap the address space at what is mapped now plus the allowance (a corrupt size
// field then fails as "out of memory" instead of swapping the machine), and an alarm a little
// after the parent's own deadline (an orphaned reader stuck in a loop ends by itself).
void arm(Server &sv, double timeout) {
    struct rlimit rl;
    if (getrlimit(RLIMIT_AS, &rl) == 0) {
        uint64_t want = vm_size() + sv.allowance;
        if (rl.rlim_max == RLIM_INFINITY || want < rl.rlim_max) {
            rl.rlim_cur = want;
            setrlimit(RLIMIT_AS, &rl);
        }
    }
    double t = std::min(std::max(timeout, 1.0) + 5.0, 1e6);
    alarm(unsigned(t));
}

void put_meta(Out &o, const GridMeta &g) {
    o.str(g.name);
    o.str(g.value_type);
    o.str(g.grid_class);
    o.str(g.vector_type);
    for (double v : g.voxel_size) o.f64(v);
    for (double v : g.transform) o.f64(v);
    o.u8(g.linear);
    o.u64(g.active_voxels);
    o.u8(g.has_bbox);
    for (int32_t v : g.bbox) o.i32(v);
    o.u8(g.saved_as_half);
    o.i64(g.point_count);
    o.u32(uint32_t(g.meta.size()));
    for (auto &kv : g.meta) {
        o.str(kv.first);
        o.str(kv.second);
    }
}

GridMeta get_meta(In &in) {
    GridMeta g;
    g.name = in.str();
    g.value_type = in.str();
    g.grid_class = in.str();
    g.vector_type = in.str();
    for (double &v : g.voxel_size) v = in.f64();
    for (double &v : g.transform) v = in.f64();
    g.linear = in.u8() != 0;
    g.active_voxels = in.u64();
    g.has_bbox = in.u8() != 0;
    for (int32_t &v : g.bbox) v = in.i32();
    g.saved_as_half = in.u8() != 0;
    g.point_count = in.i64();
    uint32_t n = in.count(8);
    for (uint32_t i = 0; i < n; ++i) {
        std::string k = in.str();
        g.meta.emplace_back(std::move(k), in.str());
    }
    return g;
}

// A file the header pass refused before OpenVDB saw it: answered with status 3 (the error, the
// reader stays), the message already tagged.
struct Refused : std::runtime_error {
    using std::runtime_error::runtime_error;
};

// where the validation's fold of a points grid's values goes (volatile: the reads stay)
volatile uint64_t fold_sink = 0;

GridBase::Ptr server_grid(Server &sv, const std::string &name) {
    if (!sv.file) throw std::runtime_error("invalid: no file open in the isolated reader");
    for (auto &g : *sv.meta)
        if (g->getName() == name) return sv.file->readGrid(name);
    throw std::runtime_error("missinggrid: " + sv.path + ": no grid named '" + name + "'");
}

void ensure_map(Server &sv, uint64_t bytes) {
    // a mapping at least as long as the request is kept: the memfd never shrinks (the parent
    // seals it against that), so a smaller frame after a larger one (the sampled frames read
    // flame and fuel too) does not map and fault the whole slot again
    if (sv.map && sv.map_len >= bytes) return;
    if (sv.map) munmap(sv.map, sv.map_len);
    sv.map = nullptr;
    sv.map_len = 0;
    struct stat st;
    if (fstat(sv.memfd, &st) != 0 || uint64_t(st.st_size) < bytes)
        throw std::runtime_error("invalid: the shared frame buffer is smaller than the request");
    void *m = mmap(nullptr, bytes, PROT_READ | PROT_WRITE, MAP_SHARED, sv.memfd, 0);
    if (m == MAP_FAILED) throw std::bad_alloc();
    sv.map = static_cast<char *>(m);
    sv.map_len = bytes;
}

void serve_one(Server &sv, const std::string &req) {
    In in(req);
    Out rep;
    char op = char(in.u8());
    switch (op) {
    case 'O': {
        std::string path = in.str();
        double timeout = in.f64();
        arm(sv, timeout);
        sv.meta.reset();
        sv.file.reset();
        sv.path = path;
        sv.fmap.reset();
        sv.plans.clear();
        // the header pass (src/vdb/header.rs) on this process's own mapping of the file: a
        // refusal is the parent's error as it would have found it, and leaves this reader as it
        // was (nothing of OpenVDB ran); a file shortened under the mapping ends this process.
        // The mapping is kept for the file's reads (the direct decoder reads the grids the
        // pass planned from it); a file that cannot be mapped is checked by reads, no plans.
        std::string refused;
        if (sv.fmap.map(path))
            refused = std::string(isolated_header_plan(
                rust::Str(path), rust::Slice<const uint8_t>(sv.fmap.at, sv.fmap.len), sv.plans));
        else
            refused = std::string(isolated_header_check(rust::Str(path)));
        if (!refused.empty()) {
            sv.fmap.reset();
            sv.plans.clear();
            throw Refused(refused);
        }
        auto metas = guarded(path, [&] {
            init_once();
            auto f = std::make_unique<io::File>(path);
            // no delayed loading / memory mapping (see open_vdb)
            f->open(false);
            sv.meta = f->readAllGridMetadata();
            sv.file = std::move(f);
            return grid_metas(*sv.file, *sv.meta, path);
        });
        rep.u8(0);
        rep.u32(uint32_t(metas.size()));
        for (auto &g : metas) put_meta(rep, g);
        break;
    }
    case 'R': {
        double timeout = in.f64();
        int threads = int(in.u32());
        int32_t b[6];
        for (int32_t &v : b) v = in.i32();
        uint64_t slot_bytes = in.u64();
        uint32_t nreq = in.count(1);
        arm(sv, timeout);
        CoordBBox bb = checked_box(b);
        size_t n = bbox_len(bb);
        guarded(sv.path, [&] { ensure_map(sv, slot_bytes); });
        const uint64_t slot_floats = slot_bytes / 4;
        for (uint32_t k = 0; k < nreq; ++k) {
            std::string name = in.str();
            bool vec3 = in.u8() != 0;
            int axis = int(int8_t(in.u8()));
            uint64_t off[3] = {in.u64(), in.u64(), in.u64()};
            guarded(sv.path + ": grid '" + name + "'", [&] {
                float *out[3] = {nullptr, nullptr, nullptr};
                for (int c = 0; c < (vec3 ? 3 : 1); ++c) {
                    if (off[c] > slot_floats || slot_floats - off[c] < n)
                        throw std::runtime_error("invalid: grid outside the shared frame buffer");
                    out[c] = reinterpret_cast<float *>(sv.map) + off[c];
                }
                // the direct decoder for the grids it reads (float / vec3s of the standard
                // tree, not staggered); OpenVDB for the others, and for a grid the decoder
                // could not decode (OpenVDB's result or error is then the file's, as before)
                bool direct = false;
                if (const GridPlanC *p = sv.fmap.at ? unique_plan(sv.plans, name) : nullptr) {
                    try {
                        direct = direct_fill(sv.fmap.at, sv.fmap.len, *p, bb, vec3, axis, out);
                    } catch (const std::exception &) {
                        direct = false;
                    }
                }
                if (!direct) {
                    GridBase::Ptr g = server_grid(sv, name);
                    fill_grid(*g, bb, vec3, axis, out, Par{false, threads}, sv.path);
                }
            });
            Out prog;
            prog.u8('g');
            prog.u32(k);
            if (!send_msg(sv.sock, prog.b)) _exit(0);
        }
        rep.u8(0);
        break;
    }
    case 'S': {
        double timeout = in.f64();
        arm(sv, timeout);
        if (!sv.meta) throw std::runtime_error("invalid: no file open in the isolated reader");
        std::vector<GridStatsPlain> all;
        for (auto &m : *sv.meta) {
            all.push_back(guarded(sv.path + ": grid '" + m->getName() + "'",
                                  [&] { return stats_of(*server_grid(sv, m->getName())); }));
        }
        rep.u8(0);
        rep.u32(uint32_t(all.size()));
        for (auto &st : all) {
            rep.u64(st.value_count);
            rep.u64(st.nonfinite);
            rep.u32(uint32_t(st.min.size()));
            for (double v : st.min) rep.f64(v);
            rep.u32(uint32_t(st.max.size()));
            for (double v : st.max) rep.f64(v);
        }
        break;
    }
    case 'V': {
        double timeout = in.f64();
        arm(sv, timeout);
        if (!sv.meta) throw std::runtime_error("invalid: no file open in the isolated reader");
        for (auto &m : *sv.meta) {
            // readGrid reads every buffer (no delayed loading); a points grid is read as the
            // parent will read it (its descriptor and arrays), here first
            guarded(sv.path + ": grid '" + m->getName() + "'", [&] {
                GridBase::Ptr g = server_grid(sv, m->getName());
                if (auto pg = gridPtrCast<points::PointDataGrid>(g)) fold_sink = fold_sink + check_points(*pg, sv.path, m->getName());
            });
        }
        rep.u8(0);
        break;
    }
    case 'T': { // test faults: 1 crash, 2 hang, 3 shrink and hole-punch the shared buffer
        uint8_t kind = in.u8();
        if (kind == 1) {
            signal(SIGSEGV, SIG_DFL);
            raise(SIGSEGV);
        }
        if (kind == 2)
            for (;;) pause();
        if (kind == 3) {
            // what a wild reader could do to the buffer the parent maps: the shrink must be
            // refused (the seal; a shrink would be a SIGBUS in the parent), the punched pages
            // read as zeros there until the next frame fills them
            struct stat st;
            if (fstat(sv.memfd, &st) != 0) throw std::runtime_error("io: fstat of the buffer failed");
            bool shrank = ftruncate(sv.memfd, 0) == 0;
            if (st.st_size > 0)
                fallocate(sv.memfd, FALLOC_FL_PUNCH_HOLE | FALLOC_FL_KEEP_SIZE, 0, st.st_size);
            if (shrank) throw std::runtime_error("invalid: the shared frame buffer could be shrunk");
        }
        rep.u8(0);
        break;
    }
    default:
        throw std::runtime_error("invalid: unknown request to the isolated OpenVDB reader");
    }
    alarm(0);
    if (!send_msg(sv.sock, rep.b)) _exit(0);
}

void close_other_fds(int a, int b) {
    if (a > b) std::swap(a, b);
    auto range = [](int lo, int hi) { // [lo, hi]
        if (lo > hi) return;
        if (close_range(unsigned(lo), unsigned(hi), 0) == 0) return;
        long top = std::min<long>(sysconf(_SC_OPEN_MAX), 1 << 16);
        for (long fd = lo; fd <= std::min<long>(hi, top); ++fd) close(int(fd));
    };
    range(3, a - 1);
    range(a + 1, b - 1);
    range(b + 1, std::numeric_limits<int>::max());
}

[[noreturn]] void server_main(int sock, int memfd) {
    // stdin/stdout/stderr to /dev/null: glibc's "malloc(): corrupted ..." and OpenVDB warnings go
    // nowhere (the parent reports), and a pipe the parent writes to sees EOF when the parent ends.
    int devnull = open("/dev/null", O_RDWR);
    if (devnull >= 0) {
        for (int fd = 0; fd < 3; ++fd) dup2(devnull, fd);
        if (devnull > 2 && devnull != sock && devnull != memfd) close(devnull);
    }
    close_other_fds(sock, memfd);
    // its own name in ps / top / perf (a fork keeps the forking thread's)
    prctl(PR_SET_NAME, "ff-isolated", 0, 0, 0);
    // out of the terminal's process group (Ctrl-C is the parent's to handle) and no core files
    setpgid(0, 0);
    struct rlimit core = {0, 0};
    setrlimit(RLIMIT_CORE, &core);
    for (int sig : {SIGSEGV, SIGBUS, SIGFPE, SIGILL, SIGABRT, SIGTERM, SIGALRM, SIGCHLD})
        signal(sig, SIG_DFL);
    for (int sig : {SIGINT, SIGQUIT, SIGPIPE, SIGHUP}) signal(sig, SIG_IGN);
    sigset_t none;
    sigemptyset(&none);
    pthread_sigmask(SIG_SETMASK, &none, nullptr);

    // Keep freed memory in the heap: each grid's tree is allocated, filled out and freed, and the
    // next grid (and frame) reuses the same pages instead of faulting fresh zeroed ones in (glibc
    // would otherwise trim the heap and unmap large blocks after every grid). Fixed thresholds
    // also stop glibc's dynamic mmap threshold from growing.
    mallopt(M_MMAP_THRESHOLD, 32 << 20);
    mallopt(M_TRIM_THRESHOLD, 256 << 20);
    Server sv;
    sv.sock = sock;
    sv.memfd = memfd;
    long pages = sysconf(_SC_PHYS_PAGES), psize = sysconf(_SC_PAGESIZE);
    sv.allowance = (pages > 0 && psize > 0) ? uint64_t(pages) * uint64_t(psize) / 2 : (8ull << 30);
    // This process is a fork of a multi-threaded one: the parent's TBB workers do not exist here.
    // TBB (OpenVDB uses it e.g. to free trees) runs on this thread alone; the dense fill uses
    // plain threads (Par{false, n}). Enter TBB once before reporting ready, so a TBB state the
    // fork caught mid-update shows up as a start timeout (the parent retries) and never as a
    // file error.
    tbb::global_control one(tbb::global_control::max_allowed_parallelism, 1);
    tbb::parallel_for(0, 2, [](int) {});
    init_once();
    Out ready;
    ready.u8(0);
    ready.str("ready");
    if (!send_msg(sock, ready.b)) _exit(0);
    for (;;) {
        uint32_t n = 0;
        if (!read_all_blocking(sock, reinterpret_cast<char *>(&n), 4) || n > MAX_MSG) _exit(0);
        std::string req(n, '\0');
        if (!read_all_blocking(sock, &req[0], n)) _exit(0);
        try {
            serve_one(sv, req);
        } catch (const Refused &e) {
            alarm(0);
            Out err;
            err.u8(3);
            err.str(std::string(e.what()).substr(0, 16384));
            if (!send_msg(sock, err.b)) _exit(0);
        } catch (const std::exception &e) {
            alarm(0);
            Out err;
            err.u8(1);
            std::string m = e.what();
            if (m.rfind("invalid: ", 0) != 0 && m.rfind("notsupported: ", 0) != 0 &&
                m.rfind("missinggrid: ", 0) != 0)
                m = "invalid: " + sv.path + ": " + m;
            err.str(m.substr(0, 16384));
            if (!send_msg(sock, err.b)) _exit(0);
        }
    }
}

// ---- the client (this process)

struct Client {
    pid_t pid = -1;
    int sock = -1;
    int memfd = -1;
    uint64_t memfd_len = 0;
    // this process's read-only shared mapping of the whole memfd (memfd_len bytes), made once per
    // growth and kept across frames and readers: its pages stay mapped, so copying a grid out is a
    // memcpy from resident memory (no pread: no per-page lookup in the shmem file). No SIGBUS (the
    // memfd cannot shrink); a reader can still zero or punch its pages, which only changes the
    // floats copied out
    const char *map = nullptr;
    uint64_t map_len = 0;
};
Client C;

// Map the memfd (all of its memfd_len bytes) read-only into this process, once per growth. The
// memfd is sealed against shrinking (F_SEAL_SHRINK, set before the first reader was forked), so no
// reader can make an access inside the mapping fault with SIGBUS; a reader may still write to its
// pages at any time (as it could under pread), which can only change the floats the parent copies
// out, never the parent's memory outside the frame arrays it copies them into.
void ensure_client_map() {
    if (C.map && C.map_len == C.memfd_len) return;
    if (C.map) munmap(const_cast<char *>(C.map), C.map_len);
    C.map = nullptr;
    C.map_len = 0;
    if (C.memfd_len == 0) return;
    void *m = mmap(nullptr, C.memfd_len, PROT_READ, MAP_SHARED | MAP_POPULATE, C.memfd, 0);
    if (m == MAP_FAILED)
        throw std::runtime_error("io: cannot map the shared frame buffer (" +
                                 std::to_string(C.memfd_len) + " bytes) [errno " +
                                 std::to_string(errno) + "]");
    C.map = static_cast<const char *>(m);
    C.map_len = C.memfd_len;
}

using Clock = std::chrono::steady_clock;

// Wait for the reader and describe how it ended ("" when it exited cleanly).
std::string reap() {
    if (C.pid <= 0) return "";
    int status = 0;
    pid_t r = 0;
    // it closed its end, so it is ending; give it a moment, then make sure
    for (int i = 0; i < 200; ++i) {
        r = waitpid(C.pid, &status, WNOHANG);
        if (r != 0) break;
        usleep(5000);
    }
    if (r == 0) {
        kill(C.pid, SIGKILL);
        while ((r = waitpid(C.pid, &status, 0)) < 0 && errno == EINTR) {
        }
    }
    if (C.sock >= 0) close(C.sock);
    C.sock = -1;
    C.pid = -1;
    if (r < 0) return "ended (status unknown)";
    if (WIFSIGNALED(status)) {
        int sig = WTERMSIG(status);
        return "crashed on this file (signal " + std::to_string(sig) + ", " + strsignal(sig) + ")";
    }
    if (WIFEXITED(status) && WEXITSTATUS(status) != 0)
        return "exited with status " + std::to_string(WEXITSTATUS(status));
    return "";
}

void kill_server() {
    if (C.pid > 0) kill(C.pid, SIGKILL);
    reap();
}

bool read_exact(int fd, char *p, size_t n, Clock::time_point deadline, bool &timed_out) {
    while (n > 0) {
        auto left = std::chrono::duration_cast<std::chrono::milliseconds>(deadline - Clock::now()).count();
        if (left <= 0) {
            timed_out = true;
            return false;
        }
        struct pollfd pfd = {fd, POLLIN, 0};
        int r = poll(&pfd, 1, int(std::min<long long>(left, 1000)));
        if (r < 0 && errno == EINTR) continue;
        if (r < 0) return false;
        if (r == 0) continue;
        ssize_t got = read(fd, p, n);
        if (got < 0 && (errno == EINTR || errno == EAGAIN)) continue;
        if (got <= 0) return false; // EOF: the reader ended
        p += got;
        n -= size_t(got);
    }
    return true;
}

// One reply; a timeout or the reader's end is the file's fault ("invalid: ...").
std::string recv_reply(const std::string &path, double timeout, Clock::time_point deadline) {
    bool timed_out = false;
    uint32_t n = 0;
    std::string m;
    if (read_exact(C.sock, reinterpret_cast<char *>(&n), 4, deadline, timed_out) && n <= MAX_MSG) {
        m.resize(n);
        if (read_exact(C.sock, &m[0], n, deadline, timed_out)) return m;
    }
    if (timed_out) {
        kill_server();
        return std::string("\x02") + "invalid: " + path + ": the OpenVDB reader did not finish within " +
               std::to_string(int(timeout)) + " s (corrupt counts?)";
    }
    std::string how = n > MAX_MSG ? (kill_server(), std::string("sent a malformed reply")) : reap();
    if (how.empty()) how = "ended without a reply";
    return std::string("\x02") + "invalid: " + path + ": the isolated OpenVDB reader " + how +
           ": the file is corrupt";
}

// Send a request and return the first reply. A reader found gone before the request was sent is
// "retry: " (not the file's fault: the caller starts a new reader and asks again).
std::string request(const std::string &msg, const std::string &path, double timeout,
                    Clock::time_point deadline) {
    if (C.pid <= 0) throw std::runtime_error("retry: the isolated OpenVDB reader is not running");
    int status = 0;
    if (waitpid(C.pid, &status, WNOHANG) != 0) {
        C.pid = -1;
        if (C.sock >= 0) close(C.sock);
        C.sock = -1;
        throw std::runtime_error("retry: the isolated OpenVDB reader had ended");
    }
    if (!send_msg(C.sock, msg)) {
        kill_server();
        throw std::runtime_error("retry: the isolated OpenVDB reader had ended");
    }
    return recv_reply(path, timeout, deadline);
}

// Status byte of a reply: 0 ok (returns the rest), 1 error (the reader is replaced: its heap may
// be corrupt), 2 the reader failed (already reaped), 3 the header pass refused the file (the
// reader stays: OpenVDB did not run), 'g' progress.
void fail_on_error(In &in, const std::string &raw, uint8_t st) {
    if (st == 0 || st == 'g') return;
    if (st == 2) throw std::runtime_error(raw.substr(1));
    if (st == 3) {
        std::string m = in.str();
        // only the tags a refusal carries (a reply is not trusted to pick any other)
        if (m.rfind("invalid: ", 0) != 0 && m.rfind("notsupported: ", 0) != 0 &&
            m.rfind("io: ", 0) != 0)
            m = "invalid: " + m;
        throw std::runtime_error(m);
    }
    std::string m = st == 1 ? in.str() : "invalid: malformed reply from the isolated OpenVDB reader";
    kill_server();
    throw std::runtime_error(m);
}

Clock::time_point deadline_of(double timeout) {
    double t = std::min(std::max(timeout, 0.001), 1e7);
    return Clock::now() + std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(t));
}

} // namespace

bool sandbox_running() { return C.pid > 0; }

void sandbox_stop() { kill_server(); }

int32_t sandbox_pid() { return int32_t(C.pid); }

void sandbox_start() {
    if (C.pid > 0) return;
    init_once();
    if (C.memfd < 0) {
        int fd = memfd_create("fireflakes-frame", MFD_CLOEXEC | MFD_ALLOW_SEALING);
        if (fd < 0)
            throw std::runtime_error("io: memfd_create failed [errno " + std::to_string(errno) + "]");
        // the reader may grow it but never shrink it under the parent: this process reads it
        // through a mapping (ensure_client_map), where a shrink would be a SIGBUS here, so a seal
        // that does not hold is an error, not a risk taken
        if (fcntl(fd, F_ADD_SEALS, F_SEAL_SHRINK | F_SEAL_SEAL) != 0 ||
            (fcntl(fd, F_GET_SEALS) & F_SEAL_SHRINK) == 0) {
            int e = errno ? errno : EINVAL;
            close(fd);
            throw std::runtime_error("io: memfd sealing failed [errno " + std::to_string(e) + "]");
        }
        C.memfd = fd;
        C.memfd_len = 0;
    }
    std::string why;
    for (int attempt = 0; attempt < 3; ++attempt) {
        int sv[2];
        if (socketpair(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0, sv) != 0)
            throw std::runtime_error("io: socketpair failed [errno " + std::to_string(errno) + "]");
        pid_t pid = fork();
        if (pid < 0) {
            int e = errno;
            close(sv[0]);
            close(sv[1]);
            throw std::runtime_error("io: fork failed [errno " + std::to_string(e) + "]");
        }
        if (pid == 0) {
            close(sv[0]);
            server_main(sv[1], C.memfd);
        }
        close(sv[1]);
        C.pid = pid;
        C.sock = sv[0];
        std::string r = recv_reply("(start)", 10.0, deadline_of(10.0));
        if (!r.empty() && r[0] == 0) return;
        why = r.empty() ? "no reply" : r.substr(1);
        kill_server();
    }
    throw std::runtime_error("io: the isolated OpenVDB reader did not start: " + why);
}

rust::Vec<GridInfoC> sandbox_open(rust::Str path_, double timeout) {
    std::string path = s(path_);
    auto deadline = deadline_of(timeout);
    Out o;
    o.u8('O');
    o.str(path);
    o.f64(timeout);
    std::string r = request(o.b, path, timeout, deadline);
    In in(r);
    uint8_t st = in.u8();
    fail_on_error(in, r, st);
    try {
        std::vector<GridMeta> metas;
        uint32_t n = in.count(64);
        for (uint32_t i = 0; i < n; ++i) metas.push_back(get_meta(in));
        return grid_infos(metas);
    } catch (...) {
        kill_server();
        throw;
    }
}

void sandbox_read(rust::Str path_, rust::Slice<const ReadReqC> reqs, rust::Slice<const int32_t> bbox,
                  uint32_t threads, double timeout, rust::Slice<float> d0, rust::Slice<float> d1,
                  rust::Slice<float> d2, rust::Slice<float> d3, rust::Slice<float> d4,
                  rust::Slice<float> d5, rust::Slice<float> d6) {
    std::string path = s(path_);
    auto deadline = deadline_of(timeout);
    CoordBBox bb = to_bbox(bbox);
    const uint64_t n = bbox_len(bb);
    rust::Slice<float> dst[7] = {d0, d1, d2, d3, d4, d5, d6};
    // compact slot layout: the used destinations one after the other
    uint64_t off[7], used = 0;
    for (int d = 0; d < 7; ++d) {
        off[d] = UINT64_MAX;
        if (dst[d].size() == 0) continue;
        if (dst[d].size() != n) throw std::runtime_error("invalid: output size mismatch");
        off[d] = used * n;
        ++used;
    }
    uint64_t slot_bytes = 0;
    if (__builtin_mul_overflow(used, n, &slot_bytes) || __builtin_mul_overflow(slot_bytes, 4, &slot_bytes) ||
        slot_bytes > uint64_t(std::numeric_limits<off_t>::max()))
        throw std::runtime_error("invalid: " + path + ": frame too large for the shared buffer");
    if (n == 0 || reqs.empty()) return;
    if (slot_bytes > C.memfd_len) {
        if (ftruncate(C.memfd, off_t(slot_bytes)) != 0) {
            // a reader may have grown the memfd past memfd_len: ftruncate down to slot_bytes is
            // then a shrink, which the seal refuses; the file is already large enough (and never
            // shrinks), so that size is fine
            int e = errno;
            struct stat st;
            if (fstat(C.memfd, &st) != 0 || uint64_t(st.st_size) < slot_bytes)
                throw std::runtime_error("io: cannot grow the shared frame buffer to " +
                                         std::to_string(slot_bytes) + " bytes: " + strerror(e));
        }
        C.memfd_len = slot_bytes;
    }
    Out o;
    o.u8('R');
    o.f64(timeout);
    o.u32(threads);
    for (int k = 0; k < 6; ++k) o.i32(bbox[k]);
    o.u64(slot_bytes);
    o.u32(uint32_t(reqs.size()));
    for (const auto &r : reqs) {
        int comps = r.vec3 ? 3 : 1;
        if (int(r.dest) + comps > 7) throw std::runtime_error("invalid: bad read request");
        o.str(std::string(r.name));
        o.u8(r.vec3);
        o.u8(uint8_t(r.axis));
        for (int c = 0; c < 3; ++c) {
            uint64_t v = c < comps ? off[r.dest + c] : 0;
            if (v == UINT64_MAX) throw std::runtime_error("invalid: read request without an output");
            o.u64(v);
        }
    }
    ensure_client_map();
    // grid k's arrays are copied out of the mapping as soon as the reader reports them, while it
    // decodes k+1 (every slot lies inside slot_bytes <= map_len: the offsets are this side's own)
    auto copy_out = [&](uint32_t k) {
        const auto &r = reqs[k];
        for (int c = 0; c < (r.vec3 ? 3 : 1); ++c) {
            auto &d = dst[r.dest + c];
            const uint64_t at = off[r.dest + c] * 4, bytes = uint64_t(d.size()) * 4;
            if (at > C.map_len || C.map_len - at < bytes)
                throw std::runtime_error("io: a grid outside the shared frame buffer");
            std::memcpy(d.data(), C.map + at, bytes);
        }
    };
    std::string r = request(o.b, path, timeout, deadline);
    std::vector<bool> done(reqs.size(), false);
    for (;;) {
        In in(r);
        uint8_t st = in.u8();
        fail_on_error(in, r, st);
        if (st == 0) break;
        uint32_t k = in.u32();
        if (k >= reqs.size() || done[k]) {
            kill_server();
            In::bad();
        }
        done[k] = true;
        copy_out(k);
        r = recv_reply(path, timeout, deadline);
    }
    for (bool d : done)
        if (!d) {
            kill_server();
            In::bad();
        }
}

rust::Vec<StatsC> sandbox_stats(rust::Str path_, double timeout) {
    std::string path = s(path_);
    Out o;
    o.u8('S');
    o.f64(timeout);
    std::string r = request(o.b, path, timeout, deadline_of(timeout));
    In in(r);
    uint8_t st = in.u8();
    fail_on_error(in, r, st);
    try {
        rust::Vec<StatsC> out;
        uint32_t n = in.count(24);
        for (uint32_t i = 0; i < n; ++i) {
            StatsC s;
            s.value_count = in.u64();
            s.nonfinite = in.u64();
            uint32_t a = in.count(8);
            for (uint32_t j = 0; j < a; ++j) s.min.push_back(in.f64());
            uint32_t b = in.count(8);
            for (uint32_t j = 0; j < b; ++j) s.max.push_back(in.f64());
            out.push_back(std::move(s));
        }
        return out;
    } catch (...) {
        kill_server();
        throw;
    }
}

void sandbox_validate(rust::Str path_, double timeout) {
    std::string path = s(path_);
    Out o;
    o.u8('V');
    o.f64(timeout);
    std::string r = request(o.b, path, timeout, deadline_of(timeout));
    In in(r);
    fail_on_error(in, r, in.u8());
}

void sandbox_test_fault(uint8_t kind, double timeout) {
    Out o;
    o.u8('T');
    o.u8(kind);
    std::string r = request(o.b, "(test)", timeout, deadline_of(timeout));
    In in(r);
    fail_on_error(in, r, in.u8());
}

} // namespace ffvdb

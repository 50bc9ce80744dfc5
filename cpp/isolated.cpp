// Isolated reads. OpenVDB 10's reader is not memory-safe on corrupt input (bloscFromStream reads
// an uncompressed chunk of the *stored* size into a buffer of the *expected* size before comparing
// the two, corrupting the heap). So untrusted files are parsed in a forked child: the child only
// reads (serially: no TBB after fork), writes dense results into a MAP_SHARED buffer and reports
// "" or an error message through a pipe; the parent learns ok / error / "crashed with signal N" /
// timeout and never parses a file that crashed the child.
#include "common.h"
#include <openvdb/tools/Dense.h>
#include <fcntl.h>
#include <poll.h>
#include <signal.h>
#include <sys/mman.h>
#include <sys/types.h>
#include <sys/wait.h>
#include <unistd.h>
#include <cerrno>
#include <chrono>
#include <cstring>
#include <functional>
#include <sstream>

namespace ffvdb {

using namespace openvdb;

struct IsoRead::Impl {
    float *data = nullptr;
    size_t len = 0; // floats
    ~Impl() {
        if (data) munmap(data, len * sizeof(float));
    }
};
IsoRead::IsoRead() = default;
IsoRead::~IsoRead() = default;

// Run `child` in a forked process. Returns "" on success, else the reason.
static std::string run_isolated(const std::string &path, double timeout_s,
                                const std::function<void()> &child) {
    init_once();
    int fds[2];
    if (pipe(fds) != 0) throw std::runtime_error("invalid: " + path + ": pipe() failed");
    pid_t pid = fork();
    if (pid < 0) {
        close(fds[0]);
        close(fds[1]);
        throw std::runtime_error("invalid: " + path + ": fork() failed");
    }
    if (pid == 0) {
        close(fds[0]);
        // glibc's "malloc(): corrupted ..." and OpenVDB warnings go nowhere; the parent reports.
        int devnull = open("/dev/null", O_WRONLY);
        if (devnull >= 0) dup2(devnull, 2);
        std::string msg;
        int code = 0;
        try {
            child();
        } catch (const std::exception &e) {
            msg = e.what();
            if (msg.empty()) msg = "unknown error";
            code = 3;
        } catch (...) {
            msg = "unknown C++ exception";
            code = 3;
        }
        size_t off = 0;
        while (off < msg.size()) {
            ssize_t n = write(fds[1], msg.data() + off, msg.size() - off);
            if (n <= 0) break;
            off += size_t(n);
        }
        close(fds[1]);
        _exit(code);
    }
    close(fds[1]);
    std::string msg;
    char buf[4096];
    auto deadline = std::chrono::steady_clock::now() + std::chrono::duration<double>(timeout_s);
    bool timed_out = false;
    for (;;) {
        auto left = std::chrono::duration_cast<std::chrono::milliseconds>(
                        deadline - std::chrono::steady_clock::now())
                        .count();
        if (left <= 0) {
            timed_out = true;
            break;
        }
        struct pollfd pfd = {fds[0], POLLIN, 0};
        int r = poll(&pfd, 1, int(std::min<long long>(left, 1000)));
        if (r < 0 && errno == EINTR) continue;
        if (r == 0) continue;
        ssize_t n = read(fds[0], buf, sizeof buf);
        if (n < 0 && errno == EINTR) continue;
        if (n <= 0) break; // EOF: the child finished (or died)
        if (msg.size() < 65536) msg.append(buf, size_t(n));
    }
    close(fds[0]);
    if (timed_out) kill(pid, SIGKILL);
    int status = 0;
    while (waitpid(pid, &status, 0) < 0 && errno == EINTR) {
    }
    if (timed_out)
        return "invalid: the OpenVDB reader did not finish within " +
               std::to_string(int(timeout_s)) + " s (corrupt counts?)";
    if (WIFSIGNALED(status)) {
        int sig = WTERMSIG(status);
        return "invalid: the OpenVDB reader crashed on this file (signal " + std::to_string(sig) +
               ", " + strsignal(sig) + "): the file is corrupt";
    }
    if (WIFEXITED(status) && WEXITSTATUS(status) == 0) return "";
    if (msg.empty())
        msg = "invalid: the OpenVDB reader failed (exit " + std::to_string(WEXITSTATUS(status)) + ")";
    return msg;
}

static std::string tag(std::string m) {
    if (m.rfind("invalid: ", 0) == 0 || m.rfind("notsupported: ", 0) == 0 ||
        m.rfind("missinggrid: ", 0) == 0)
        return m;
    return "invalid: " + m;
}

rust::String validate_isolated(rust::Str path_, double timeout_s) {
    std::string path = s(path_);
    std::string why = run_isolated(path, timeout_s, [&] {
        io::File file(path);
        file.open(false);
        auto meta = file.readAllGridMetadata();
        for (auto &g : *meta) {
            try {
                GridBase::Ptr full = file.readGrid(g->getName());
                (void)full->activeVoxelCount();
            } catch (const std::exception &e) {
                throw std::runtime_error("grid '" + g->getName() + "': " + e.what());
            }
        }
    });
    if (why.rfind("invalid: ", 0) == 0) why = why.substr(9);
    return rust::String(why);
}

std::unique_ptr<IsoRead> read_dense_isolated(rust::Str path_, rust::Str names_,
                                             rust::Slice<const uint8_t> kinds,
                                             rust::Slice<const int32_t> boxes, double timeout_s) {
    std::string path = s(path_);
    std::vector<std::string> names;
    {
        std::stringstream ss(s(names_));
        std::string n;
        while (std::getline(ss, n, '\n')) names.push_back(n);
    }
    size_t nreq = kinds.size();
    if (names.size() != nreq || boxes.size() != 6 * nreq)
        throw std::runtime_error("invalid: " + path + ": bad isolated read request");
    std::vector<CoordBBox> bbs(nreq);
    std::vector<size_t> offs(nreq + 1, 0);
    for (size_t r = 0; r < nreq; ++r) {
        bbs[r] = CoordBBox(Coord(boxes[6 * r], boxes[6 * r + 1], boxes[6 * r + 2]),
                           Coord(boxes[6 * r + 3], boxes[6 * r + 4], boxes[6 * r + 5]));
        offs[r + 1] = offs[r] + bbox_len(bbs[r]) * (kinds[r] == 1 ? 3 : 1);
    }
    auto out = std::make_unique<IsoRead>();
    out->impl = std::make_unique<IsoRead::Impl>();
    size_t total = std::max<size_t>(offs[nreq], 1);
    void *mem = mmap(nullptr, total * sizeof(float), PROT_READ | PROT_WRITE,
                     MAP_SHARED | MAP_ANONYMOUS, -1, 0);
    if (mem == MAP_FAILED)
        throw std::runtime_error("invalid: " + path + ": cannot map " +
                                 std::to_string(total * sizeof(float)) + " bytes");
    out->impl->data = static_cast<float *>(mem);
    out->impl->len = total;
    float *base = out->impl->data;
    std::string why = run_isolated(path, timeout_s, [&] {
        io::File file(path);
        file.open(false);
        for (size_t r = 0; r < nreq; ++r) {
            const std::string &grid = names[r];
            guarded(path + ": grid '" + grid + "'", [&] {
                GridBase::Ptr g = file.readGrid(grid);
                size_t n = bbox_len(bbs[r]);
                float *dst = base + offs[r];
                if (kinds[r] == 0) {
                    if (auto fg = gridPtrCast<FloatGrid>(g)) {
                        tools::Dense<float, tools::LayoutXYZ> dense(bbs[r], dst);
                        tools::copyToDense(*fg, dense, true);
                    } else if (auto dg = gridPtrCast<DoubleGrid>(g)) {
                        std::vector<double> tmp(n);
                        tools::Dense<double, tools::LayoutXYZ> dense(bbs[r], tmp.data());
                        tools::copyToDense(*dg, dense, true);
                        for (size_t i = 0; i < n; ++i) dst[i] = float(tmp[i]);
                    } else {
                        throw std::runtime_error("notsupported: " + path + ": grid '" + grid +
                                                 "' has value type " + g->valueType() +
                                                 ", expected float or double");
                    }
                } else {
                    std::vector<Vec3f> tmp(n);
                    if (auto vg = gridPtrCast<Vec3SGrid>(g)) {
                        tools::Dense<Vec3f, tools::LayoutXYZ> dense(bbs[r], tmp.data());
                        tools::copyToDense(*vg, dense, true);
                    } else if (auto vd = gridPtrCast<Vec3DGrid>(g)) {
                        std::vector<Vec3d> t2(n);
                        tools::Dense<Vec3d, tools::LayoutXYZ> dense(bbs[r], t2.data());
                        tools::copyToDense(*vd, dense, true);
                        for (size_t i = 0; i < n; ++i) tmp[i] = Vec3f(t2[i]);
                    } else {
                        throw std::runtime_error("notsupported: " + path + ": grid '" + grid +
                                                 "' has value type " + g->valueType() +
                                                 ", expected vec3s or vec3d");
                    }
                    float *x = dst, *y = dst + n, *z = dst + 2 * n;
                    for (size_t i = 0; i < n; ++i) {
                        x[i] = tmp[i][0];
                        y[i] = tmp[i][1];
                        z[i] = tmp[i][2];
                    }
                }
                return 0;
            });
        }
    });
    if (!why.empty()) throw std::runtime_error(tag(why));
    return out;
}

rust::Slice<const float> iso_data(const IsoRead &r) {
    return rust::Slice<const float>(r.impl->data, r.impl->len);
}

} // namespace ffvdb

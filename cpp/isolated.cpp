// Isolated reads. OpenVDB 10's reader is not memory-safe on corrupt input (bloscFromStream reads
// an uncompressed chunk of the *stored* size into a buffer of the *expected* size before comparing
// the two, corrupting the heap). So untrusted files are first read in a forked child that only
// reads (no TBB after fork) and reports "" or an error message through a pipe; the parent learns
// ok / error / "crashed with signal N" / timeout and never parses a file that crashed the child.
// (A variant where the child did the whole dense read into a MAP_SHARED buffer measured slower
// than validate-then-read: ~160 ms vs ~50 ms extra on the 65x130x130 bench frame.)
#include "common.h"
#include <fcntl.h>
#include <poll.h>
#include <signal.h>
#include <sys/types.h>
#include <sys/wait.h>
#include <unistd.h>
#include <cerrno>
#include <chrono>
#include <cstring>
#include <functional>

namespace ffvdb {

using namespace openvdb;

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


rust::String validate_isolated(rust::Str path_, double timeout_s) {
    std::string path = s(path_);
    std::string why = run_isolated(path, timeout_s, [&] {
        io::File file(path);
        file.open(false);
        auto meta = file.readAllGridMetadata();
        for (auto &g : *meta) {
            try {
                // readGrid reads every buffer (no delayed loading). Nothing else here: e.g.
                // activeVoxelCount() runs a TBB reduction, and TBB is not usable after fork.
                GridBase::Ptr full = file.readGrid(g->getName());
                (void)full;
            } catch (const std::exception &e) {
                throw std::runtime_error("grid '" + g->getName() + "': " + e.what());
            }
        }
    });
    if (why.rfind("invalid: ", 0) == 0) why = why.substr(9);
    return rust::String(why);
}

} // namespace ffvdb

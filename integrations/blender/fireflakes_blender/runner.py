"""Run the fireflakes tool as a child process (no bpy: testable in any Python).

The CLI contract the add-on relies on (fireflakes `run`, see README "Blender"):

    fireflakes --progress plain run --input PATTERN --frames A-B --output DIR/flakes.usda
               --method neural|physics [--amount TH] --seed S --missing error|hold|skip [EXTRA...]

- `PATTERN` carries a frame token (`####` or `$F`); `--output` has none and names one animated
  `.usda` stage (time samples per frame, startTimeCode/endTimeCode = A/B).
- `--progress plain` prints `PROGRESS n/N <what> <detail>` lines on stderr, one per step.
- Exit 0 on success; any other code is a failure whose reason is on stderr (the last lines are
  shown to the user). Exit 2 is the tool's "bad input" code.
"""
import collections
import os
import re
import shlex
import shutil
import signal
import subprocess
import threading
import time

PROGRESS = re.compile(r"^PROGRESS (\d+)/(\d+)(?: (\S+))?(?: (.*))?$")
OUTPUT_NAME = "flakes.usda"
TAIL_LINES = 12


class RunnerError(RuntimeError):
    """A failure to report to the user as is (names the binary, the exit code, the stderr tail)."""


def resolve_binary(binary):
    """Absolute path of the tool: a bare name is looked up on PATH, a path must be executable."""
    binary = (binary or "").strip() or "fireflakes"
    if os.sep in binary or (os.altsep and os.altsep in binary):
        path = os.path.abspath(os.path.expanduser(binary))
        if not os.path.isfile(path):
            raise RunnerError(f"fireflakes binary not found: {path} does not exist (set the path in "
                              "Preferences > Add-ons > fireflakes)")
        if not os.access(path, os.X_OK):
            raise RunnerError(f"fireflakes binary {path} is not executable")
        return path
    found = shutil.which(binary)
    if not found:
        raise RunnerError(f"fireflakes binary not found: {binary!r} is not on PATH (set its path in "
                          "Preferences > Add-ons > fireflakes)")
    return found


def build_command(binary, pattern, first, last, output, method="neural", amount=1.0, seed=0,
                  missing="error", extra_args=""):
    """The argument vector of one run (no shell: tokens such as $F reach the tool untouched)."""
    if method not in ("neural", "physics"):
        raise RunnerError(f"method must be neural or physics, got {method!r}")
    if missing not in ("error", "hold", "skip"):
        raise RunnerError(f"missing must be error, hold or skip, got {missing!r}")
    if last < first:
        raise RunnerError(f"frame range {first}-{last}: the end is before the start")
    cmd = [binary, "--progress", "plain", "run", "--input", pattern, "--frames", f"{first}-{last}",
           "--output", output, "--method", method]
    if method == "neural":
        cmd += ["--amount", repr(float(amount))]
    cmd += ["--seed", str(int(seed)), "--missing", missing]
    try:
        cmd += shlex.split(extra_args or "")
    except ValueError as e:
        raise RunnerError(f"extra arguments {extra_args!r}: {e}") from None
    return cmd


def parse_progress(line):
    """(done, total, what, detail) of a `PROGRESS n/N what detail` line, else None."""
    m = PROGRESS.match(line.strip())
    if not m:
        return None
    return int(m.group(1)), int(m.group(2)), m.group(3) or "", m.group(4) or ""


class Run:
    """One child process; stderr/stdout are drained by threads so polling never blocks.

    `poll()` returns None while running, else the exit code. `progress` is (done, total) of the
    last PROGRESS line, `what`/`detail` its words after the count (`run`: "frames", "frame 3 born
    12 alive 40"). `tail()` gives the last stderr lines (the reason of a failure)."""

    def __init__(self, cmd, env=None):
        self.cmd = list(cmd)
        self.progress = (0, 0)
        self.what = ""
        self.detail = ""
        self._stderr = collections.deque(maxlen=200)
        self._stdout = collections.deque(maxlen=200)
        self._lock = threading.Lock()
        self._events = collections.deque()
        self.started = time.time()  # wall clock, to compare with the output's mtime
        try:
            self.proc = subprocess.Popen(self.cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                         stderr=subprocess.PIPE, env=env, text=True, errors="replace",
                                         bufsize=1, start_new_session=(os.name == "posix"))
        except OSError as e:
            raise RunnerError(f"cannot start {self.cmd[0]}: {e}") from None
        self._threads = [threading.Thread(target=self._drain, args=(self.proc.stderr, True), daemon=True),
                         threading.Thread(target=self._drain, args=(self.proc.stdout, False), daemon=True)]
        for t in self._threads:
            t.start()
        _RUNNING.add(self)

    def _drain(self, stream, is_err):
        for line in stream:
            line = line.rstrip("\n")
            with self._lock:
                p = parse_progress(line) if is_err else None
                if p:
                    self.progress = (p[0], p[1])
                    self.what, self.detail = p[2], p[3]
                    self._events.append(("progress", line))
                else:
                    (self._stderr if is_err else self._stdout).append(line)
                    self._events.append(("stderr" if is_err else "stdout", line))
        stream.close()

    def events(self):
        """Lines seen since the last call: [(kind, line)], kind progress|stderr|stdout."""
        with self._lock:
            out = list(self._events)
            self._events.clear()
        return out

    def poll(self):
        code = self.proc.poll()
        if code is not None:
            self._join()
        return code

    def wait(self, timeout=None):
        code = self.proc.wait(timeout)
        self._join()
        return code

    def _join(self):
        for t in self._threads:
            t.join(timeout=5)
        _RUNNING.discard(self)

    def tail(self, n=TAIL_LINES):
        with self._lock:
            lines = [x for x in self._stderr if x.strip()]
        return lines[-n:]

    def _signal(self, sig):
        """Signal the child's whole process group (it runs in its own session), so helper
        processes it forked stop with it; falls back to the child alone."""
        try:
            if os.name == "posix":
                os.killpg(self.proc.pid, sig)
            else:
                self.proc.send_signal(sig)
        except (ProcessLookupError, PermissionError):
            pass

    def cancel(self, grace=3.0):
        """Stop the child and its process group: SIGTERM, then SIGKILL after `grace` seconds."""
        if self.proc.poll() is None:
            self._signal(signal.SIGTERM)
            try:
                self.proc.wait(grace)
            except subprocess.TimeoutExpired:
                pass
        # whatever of the group is left (the child ignoring SIGTERM, or a forked helper)
        self._signal(signal.SIGKILL if os.name == "posix" else signal.SIGTERM)
        self.proc.wait()
        self._join()

    def failure(self, code):
        """The message for a non-zero exit: code plus the last stderr lines."""
        tail = self.tail()
        why = ("\n" + "\n".join(tail)) if tail else " (nothing on stderr)"
        return f"fireflakes exited with code {code}:{why}"


_RUNNING = set()


def cancel_all():
    """Stop every child still running (add-on unregister, Blender exit)."""
    for r in list(_RUNNING):
        r.cancel(grace=1.0)

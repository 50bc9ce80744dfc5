#!/usr/bin/env python3
"""Unit tests of the add-on's bpy-free parts: sequence discovery, the command line, progress lines,
and the child-process runner against small shell scripts (no bpy, no fireflakes binary needed).

    python3 integrations/blender/tests/test_sequence.py     (or: python3 -m pytest FILE)
"""
import os
import stat
import sys
import tempfile
import textwrap
import time
import unittest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from fireflakes_blender import runner, sequence  # noqa: E402


def touch(d, *names):
    for n in names:
        with open(os.path.join(d, n), "wb") as f:
            f.write(b"x")


class SequenceTest(unittest.TestCase):
    def setUp(self):
        self.tmp = tempfile.TemporaryDirectory()
        self.d = self.tmp.name

    def tearDown(self):
        self.tmp.cleanup()

    def test_padded_sequence_from_any_frame(self):
        touch(self.d, *[f"fire_{f:04d}.vdb" for f in range(3, 9)], "fire_0005.vdb.bak", "smoke_0004.vdb")
        s = sequence.find_sequence(os.path.join(self.d, "fire_0007.vdb"))
        self.assertEqual(s.pattern, os.path.join(self.d, "fire_####.vdb"))
        self.assertEqual(s.houdini_pattern, os.path.join(self.d, "fire_$F4.vdb"))
        self.assertEqual((s.first, s.last, s.missing), (3, 8, []))
        self.assertEqual(s.path_for(12), os.path.join(self.d, "fire_0012.vdb"))

    def test_frame_past_the_padding_belongs(self):
        touch(self.d, "f.0998.vdb", "f.0999.vdb", "f.10000.vdb")
        s = sequence.find_sequence(os.path.join(self.d, "f.10000.vdb"))
        self.assertEqual((s.pad, s.frames), (4, [998, 999, 10000]))

    def test_unpadded(self):
        touch(self.d, "fire7.vdb", "fire8.vdb", "fire10.vdb", "fire08.vdb")
        s = sequence.find_sequence(os.path.join(self.d, "fire8.vdb"))
        self.assertEqual(s.pattern, os.path.join(self.d, "fire$F.vdb"))
        self.assertEqual(s.frames, [7, 8, 10])
        self.assertEqual(s.missing, [9])

    def test_last_digit_run_is_the_frame(self):
        touch(self.d, "shot2_fire.0001.vdb", "shot2_fire.0002.vdb", "shot3_fire.0003.vdb")
        s = sequence.find_sequence(os.path.join(self.d, "shot2_fire.0001.vdb"))
        self.assertEqual(s.frames, [1, 2])
        self.assertTrue(s.pattern.endswith("shot2_fire.####.vdb"))

    def test_not_a_sequence(self):
        touch(self.d, "fire_0001.vdb", "fire.vdb")
        for name, needle in (("fire_0001.vdb", "no other frame"), ("fire.vdb", "no frame number")):
            with self.assertRaises(sequence.SequenceError) as c:
                sequence.find_sequence(os.path.join(self.d, name))
            self.assertIn("not part of a frame sequence", str(c.exception))
            self.assertIn(needle, str(c.exception))
            self.assertIn(name, str(c.exception))

    def test_missing_file(self):
        with self.assertRaises(sequence.SequenceError) as c:
            sequence.find_sequence(os.path.join(self.d, "nope_0001.vdb"))
        self.assertIn("no such file", str(c.exception))

    def test_mixed_padding_is_refused(self):
        touch(self.d, "a_001.vdb", "a_0002.vdb", "a_1000.vdb")
        with self.assertRaises(sequence.SequenceError) as c:
            sequence.find_sequence(os.path.join(self.d, "a_1000.vdb"))
        self.assertIn("several paddings", str(c.exception))


class CommandTest(unittest.TestCase):
    def test_neural_command(self):
        cmd = runner.build_command("/bin/ff", "/c/fire_####.vdb", 1, 16, "/o/flakes.usda", method="neural",
                                   amount=0.5, seed=3, extra_args="--velocity-unit voxels-per-time-unit --fps 30")
        self.assertEqual(cmd, ["/bin/ff", "--progress", "plain", "run", "--input", "/c/fire_####.vdb",
                               "--frames", "1-16", "--output", "/o/flakes.usda", "--method", "neural",
                               "--amount", "0.5", "--seed", "3", "--missing", "error",
                               "--velocity-unit", "voxels-per-time-unit", "--fps", "30"])

    def test_physics_has_no_amount(self):
        cmd = runner.build_command("ff", "p_$F.vdb", 5, 5, "o.usda", method="physics", amount=0.2, missing="hold")
        self.assertNotIn("--amount", cmd)
        self.assertEqual(cmd[cmd.index("--missing") + 1], "hold")

    def test_bad_arguments(self):
        for kw, needle in ((dict(method="magic"), "method"), (dict(missing="maybe"), "missing"),
                           (dict(first=9, last=2), "before the start"), (dict(extra_args="--x 'open"), "extra")):
            a = dict(binary="ff", pattern="p_$F.vdb", first=1, last=2, output="o.usda")
            a.update(kw)
            with self.assertRaises(runner.RunnerError) as c:
                runner.build_command(**a)
            self.assertIn(needle, str(c.exception))

    def test_progress_lines(self):
        self.assertEqual(runner.parse_progress("PROGRESS 3/16 frames 3"), (3, 16, "frames", "3"))
        # the line `fireflakes --progress plain run` prints (src/cli/run.rs)
        self.assertEqual(runner.parse_progress("PROGRESS 3/16 frames frame 3 born 1472 alive 3945"),
                         (3, 16, "frames", "frame 3 born 1472 alive 3945"))
        self.assertEqual(runner.parse_progress("PROGRESS 1/2"), (1, 2, "", ""))
        self.assertIsNone(runner.parse_progress("progress 1/2 frames"))
        self.assertIsNone(runner.parse_progress("error: PROGRESS 1/2"))


class RunnerTest(unittest.TestCase):
    """The runner against tiny shell scripts standing in for a child process (not for the tool)."""

    def script(self, body):
        fd, path = tempfile.mkstemp(suffix=".sh")
        with os.fdopen(fd, "w") as f:
            f.write("#!/bin/sh\n" + textwrap.dedent(body))
        os.chmod(path, os.stat(path).st_mode | stat.S_IXUSR)
        self.addCleanup(os.remove, path)
        return path

    def test_progress_and_exit(self):
        s = self.script("""\
            for i in 1 2 3; do echo "PROGRESS $i/3 frames $i" >&2; done
            echo "some stdout"
            exit 0
        """)
        r = runner.Run([s])
        self.assertEqual(r.wait(30), 0)
        self.assertEqual(r.progress, (3, 3))
        kinds = [k for k, _ in r.events()]
        self.assertEqual(kinds.count("progress"), 3)
        self.assertIn("stdout", kinds)

    def test_failure_message_has_the_stderr_tail(self):
        s = self.script("""\
            i=0; while [ $i -lt 30 ]; do echo "noise $i" >&2; i=$((i+1)); done
            echo "error: --input: frame 17 missing: /c/fire_0017.vdb" >&2
            exit 2
        """)
        r = runner.Run([s])
        code = r.wait(30)
        msg = r.failure(code)
        self.assertIn("exited with code 2", msg)
        self.assertIn("fire_0017.vdb", msg)
        self.assertNotIn("noise 0\n", msg)
        self.assertLessEqual(len(r.tail()), runner.TAIL_LINES)

    def test_cancel_kills_the_child(self):
        s = self.script("""\
            trap '' TERM
            echo "PROGRESS 1/100 frames 1" >&2
            sleep 60
        """)
        r = runner.Run([s])
        while r.progress == (0, 0):  # the script is past its trap
            time.sleep(0.01)
        t = time.monotonic()
        r.cancel(grace=0.5)
        self.assertIsNotNone(r.proc.poll())
        self.assertNotIn(r, runner._RUNNING)
        # the grandchild (sleep) went with it: the pipes closed at once, no 5 s join timeout
        self.assertLess(time.monotonic() - t, 3.0)
        self.assertFalse(any(t.is_alive() for t in r._threads))

    def test_resolve_binary(self):
        with self.assertRaises(runner.RunnerError) as c:
            runner.resolve_binary("fireflakes-surely-not-on-path-xyz")
        self.assertIn("not on PATH", str(c.exception))
        with self.assertRaises(runner.RunnerError) as c:
            runner.resolve_binary("/nonexistent/dir/fireflakes")
        self.assertIn("does not exist", str(c.exception))
        self.assertEqual(runner.resolve_binary("sh"), __import__("shutil").which("sh"))


if __name__ == "__main__":
    unittest.main(verbosity=2)

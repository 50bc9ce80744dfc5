"""Find the frame sequence a file belongs to (no bpy: testable in any Python).

`find_sequence("/cache/fire_0007.vdb")` looks at the last run of digits in the file name, lists the
directory for names with the same prefix and suffix, and returns the pattern in the tool's syntax
(`fire_####.vdb` for zero-padded frames, `fire_$F.vdb` for unpadded ones) with the frames on disk.
A name without digits, or a directory holding only that one frame, is not a sequence: a
`SequenceError` says so, naming the file.

Padding follows the tool (fireflakes' `sequence.rs`): `####` means "at least four digits", so frame
10000 of a `####` sequence is `fire_10000.vdb`; a name whose digits start with `0` is padded to its
digit count. Negative frames are not recognised (a `-` before the digits stays in the prefix).
"""
import os
import re

_DIGITS = re.compile(r"(\d+)(?!.*\d)")


class SequenceError(ValueError):
    """The file is not part of a frame sequence (message names the file)."""


class Sequence:
    """A frame sequence on disk: `pattern` (tool syntax), `frames` (sorted ints), `missing`."""

    def __init__(self, directory, prefix, suffix, pad, frames):
        self.directory = directory
        self.prefix = prefix
        self.suffix = suffix
        self.pad = pad  # None: unpadded ($F)
        self.frames = frames

    @property
    def token(self):
        return "$F" if self.pad is None else "#" * self.pad

    @property
    def pattern(self):
        """Full path with the frame token, e.g. /cache/fire_####.vdb."""
        return os.path.join(self.directory, f"{self.prefix}{self.token}{self.suffix}")

    @property
    def houdini_pattern(self):
        """The same pattern with Houdini's token ($F4), for display."""
        tok = "$F" if self.pad is None else f"$F{self.pad}"
        return os.path.join(self.directory, f"{self.prefix}{tok}{self.suffix}")

    @property
    def first(self):
        return self.frames[0]

    @property
    def last(self):
        return self.frames[-1]

    @property
    def missing(self):
        """Frames between first and last that are not on disk."""
        have = set(self.frames)
        return [f for f in range(self.first, self.last + 1) if f not in have]

    def path_for(self, frame):
        digits = str(frame) if self.pad is None else f"{frame:0{self.pad}d}"
        return os.path.join(self.directory, f"{self.prefix}{digits}{self.suffix}")

    def __repr__(self):
        return f"Sequence({self.pattern!r}, frames {self.first}-{self.last}, {len(self.frames)} on disk)"


def split_name(name):
    """(prefix, digits, suffix) of the last run of digits in a file name, or None."""
    m = _DIGITS.search(name)
    if not m:
        return None
    return name[: m.start()], m.group(1), name[m.end():]


def find_sequence(path, min_frames=2):
    """The sequence `path` belongs to. Raises SequenceError when it is not part of one."""
    path = os.path.abspath(path)
    directory, name = os.path.split(path)
    if not os.path.isfile(path):
        raise SequenceError(f"{path}: no such file")
    parts = split_name(name)
    if parts is None:
        raise SequenceError(
            f"{path}: not part of a frame sequence (no frame number in the file name; "
            "expected e.g. fire_0001.vdb)"
        )
    prefix, digits, suffix = parts
    candidates = {}
    for other in os.listdir(directory or "."):
        p = split_name(other)
        if p is None or p[0] != prefix or p[2] != suffix:
            continue
        if not os.path.isfile(os.path.join(directory, other)):
            continue
        candidates[other] = p[1]
    padded_widths = {len(d) for d in candidates.values() if len(d) > 1 and d.startswith("0")}
    if digits.startswith("0") and len(digits) > 1:
        pad = len(digits)
    else:
        # no leading zero: frame 1000 of a #### sequence, or an unpadded ($F) sequence
        fits = {w for w in padded_widths if w <= len(digits)}
        if len(fits) > 1:
            raise SequenceError(
                f"{path}: the files beside it use several paddings "
                f"({', '.join(str(w) for w in sorted(fits))} digits); cannot tell the sequence"
            )
        pad = fits.pop() if fits else None
    frames = set()
    for other, d in candidates.items():
        # keep the names the pattern reproduces exactly (the tool's round-trip rule)
        f = int(d)
        want = str(f) if pad is None else f"{f:0{pad}d}"
        if want == d:
            frames.add(f)
    seq = Sequence(directory, prefix, suffix, pad, sorted(frames))
    if len(seq.frames) < min_frames:
        raise SequenceError(
            f"{path}: not part of a frame sequence: no other frame of {seq.houdini_pattern} "
            f"is in {directory or '.'}"
        )
    return seq

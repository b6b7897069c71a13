"""Grasp annotation readers: Cornell ``pcd*cpos.txt``, OCID-Grasp ``Annotations/*.txt``, Jacquard
``*_grasps.txt``, equal to GR-ConvNet's loaders (skumra/robotic-grasping@183c6f6
``GraspRectangles.load_from_cornell_file`` / ``load_from_jacquard_file``).

Every reader returns a :class:`GraspFile`: ``points`` (M, 4, 2) float64 corner points
``(row, col)``, ``native`` (the file's own numbers for the rectangles kept) and ``skipped``, one
:class:`Skipped` per rectangle left out, naming file, line and reason. Nothing is dropped
without being listed there.

Where the reference skips a rectangle (a Cornell corner with NaN, which it drops through a
``ValueError``), we skip it too and list it. Where the reference would crash, misparse or
silently skip a malformed line (wrong field count, text that is not a number, a truncated
rectangle), we raise :class:`GraspFormatError` naming file and line, unless the caller asks for
``on_error="skip"``, which lists the rectangle in ``skipped`` instead. Blank lines carry no
data and are ignored.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from hmt_jax.grasp.geometry import grasp_to_points

ON_ERROR = ("raise", "skip")


class GraspFormatError(ValueError):
    """A malformed grasp annotation; the message names the file and the 1-based line."""

    def __init__(self, path, line: int, reason: str):
        self.path = str(path)
        self.line = line
        self.reason = reason
        super().__init__(f"{self.path}:{line}: {reason}")


@dataclasses.dataclass(frozen=True)
class Skipped:
    """A rectangle left out: ``line`` is the 1-based line of the offending value."""

    path: str
    line: int
    reason: str


@dataclasses.dataclass
class GraspFile:
    """points (M, 4, 2) float64 ``(row, col)``; native: Cornell/OCID (M, 4, 2) ``x y`` as written,
    Jacquard (M, 5) ``x, y, theta_deg, opening, jaw`` as written (unscaled); skipped rectangles."""

    points: np.ndarray
    native: np.ndarray | None
    skipped: list[Skipped]


def _check_on_error(on_error: str) -> None:
    if on_error not in ON_ERROR:
        raise ValueError(f"on_error must be one of {ON_ERROR}, got {on_error!r}")


def _read_text(path) -> str:
    try:
        with open(path, encoding="utf-8", errors="strict", newline=None) as f:
            return f.read()
    except UnicodeDecodeError as e:
        raise GraspFormatError(path, 1, f"not a UTF-8 text file ({e})") from None


def _content_lines(text: str) -> list[str]:
    # Universal newlines (CRLF, LF, CR) like open() in text mode; trailing blank lines dropped.
    lines = text.splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    return lines


def parse_cornell_text(text: str, path="<text>", *, on_error: str = "raise") -> GraspFile:
    """Parses a Cornell/OCID body: 4 lines ``x y`` a rectangle, corners rounded half-to-even.

    The reference rounds each corner with ``int(round(float(v)))`` and reads 4 physical lines
    per rectangle; we do the same, so a file reads identically. A rectangle with a NaN or
    infinite corner is skipped and listed (the reference skips NaN; inf would crash it).
    """
    _check_on_error(on_error)
    lines = _content_lines(text)
    points, native, skipped = [], [], []
    for start in range(0, len(lines), 4):
        group = lines[start : start + 4]
        corners = []
        problem = None
        for j, line in enumerate(group):
            lineno = start + j + 1
            fields = line.split()
            if len(fields) != 2:
                problem = (lineno, f"expected 2 numbers 'x y', got {line.strip()!r}", True)
                break
            try:
                x, y = float(fields[0]), float(fields[1])
            except ValueError:
                problem = (lineno, f"not a number in {line.strip()!r}", True)
                break
            if not (math.isfinite(x) and math.isfinite(y)):
                problem = (lineno, f"non-finite corner {line.strip()!r}", False)
                break
            corners.append((x, y))
        if problem is None and len(group) < 4:
            problem = (start + len(group), f"truncated rectangle: {len(group)} of 4 corners", True)
        if problem is not None:
            lineno, reason, malformed = problem
            if malformed and on_error == "raise":
                raise GraspFormatError(path, lineno, reason)
            skipped.append(Skipped(str(path), lineno, reason))
            continue
        xy = np.array(corners, dtype=np.float64)  # (4, 2) x, y as written
        native.append(xy)
        points.append(np.rint(xy[:, ::-1]))  # (row, col); rint is round-half-even like round()
    return GraspFile(
        np.array(points, dtype=np.float64).reshape(-1, 4, 2),
        np.array(native, dtype=np.float64).reshape(-1, 4, 2),
        skipped,
    )


def read_cornell_grasps(path, *, on_error: str = "raise") -> GraspFile:
    """Cornell ``pcd*cpos.txt`` -> GraspFile (see :func:`parse_cornell_text`)."""
    return parse_cornell_text(_read_text(path), path, on_error=on_error)


def read_ocid_grasps(path, *, on_error: str = "raise") -> GraspFile:
    """OCID-Grasp ``Annotations/*.txt``: Cornell-style 4-line rectangles, read the same way."""
    return parse_cornell_text(_read_text(path), path, on_error=on_error)


def parse_jacquard_text(
    text: str, path="<text>", scale: float = 1.0, *, on_error: str = "raise"
) -> GraspFile:
    """Parses a Jacquard body: one grasp a line, ``x;y;theta_deg;opening;jaw``.

    As the reference: center ``(y, x)``, angle ``-theta / 180 * pi`` (Jacquard's angles are
    flipped), length = opening, width = jaw, points from ``Grasp.as_gr`` then multiplied by
    ``scale``. The reference cuts the last character of every line (the newline), which would
    eat a digit on a last line without one; we strip whitespace instead.
    """
    _check_on_error(on_error)
    native, skipped = [], []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        fields = line.strip().split(";")
        reason = None
        if len(fields) != 5:
            reason = f"expected 5 fields 'x;y;theta;opening;jaw', got {line.strip()!r}"
        else:
            try:
                vals = [float(v) for v in fields]
            except ValueError:
                reason = f"not a number in {line.strip()!r}"
        if reason is not None:
            if on_error == "raise":
                raise GraspFormatError(path, lineno, reason)
            skipped.append(Skipped(str(path), lineno, reason))
            continue
        if not all(math.isfinite(v) for v in vals):
            skipped.append(Skipped(str(path), lineno, f"non-finite value in {line.strip()!r}"))
            continue
        native.append(vals)
    nat = np.array(native, dtype=np.float64).reshape(-1, 5)
    x, y, theta, opening, jaw = nat.T
    # Same operation order as the reference: (-theta / 180.0) * pi.
    pts = grasp_to_points(np.stack([y, x], axis=-1), -theta / 180.0 * np.pi, opening, jaw)
    if scale != 1.0:
        pts = pts * scale
    return GraspFile(pts.reshape(-1, 4, 2), nat, skipped)


def read_jacquard_grasps(path, scale: float = 1.0, *, on_error: str = "raise") -> GraspFile:
    """Jacquard ``*_grasps.txt`` -> GraspFile (see :func:`parse_jacquard_text`)."""
    return parse_jacquard_text(_read_text(path), path, scale, on_error=on_error)

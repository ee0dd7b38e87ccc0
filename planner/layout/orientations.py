"""Candidate build orientations of a part: rotations that bring a direction of the part up (+z).

An even spread over the sphere of directions (a Fibonacci lattice: equal areas per point, no
clustering at the poles), the file's own orientation (the identity) and any the user lists.
The rotation about z is left to the placement (:mod:`planner.layout.placement`): it moves the
footprint but leaves every layer's section the same.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from planner.errors import PlannerError

GOLDEN_ANGLE_RAD = np.pi * (3.0 - np.sqrt(5.0))


@dataclass(frozen=True)
class Orientation:
    origin: str  # "file" (as in the STL), "sphere" (the lattice), "user" (--rotations FILE, line n)
    rotation: np.ndarray  # (3, 3), proper: part frame -> build frame

    @property
    def up(self) -> np.ndarray:
        """The part's direction (3,) [1] that points up (+z) in the build."""
        return self.rotation[2].copy()


def fibonacci_directions(n: int) -> np.ndarray:
    """``n`` unit vectors (n, 3) spread evenly over the sphere (a Fibonacci lattice)."""
    i = np.arange(n)
    z = 1.0 - (2.0 * i + 1.0) / n
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    phi = GOLDEN_ANGLE_RAD * i
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def rotation_up(direction: np.ndarray) -> np.ndarray:
    """The rotation (3, 3) that turns ``direction`` (3,) onto +z, the least such turn."""
    import trimesh

    d = np.asarray(direction, float)
    return trimesh.geometry.align_vectors(d / np.linalg.norm(d), [0.0, 0.0, 1.0])[:3, :3]


def candidate_orientations(n: int, user: list[Orientation] = ()) -> list[Orientation]:
    """The file's own orientation, then ``n`` over the sphere, then the user's."""
    if n < 0:
        raise PlannerError(f"--orientations {n}: expected a number of orientations >= 0")
    out = [Orientation("file", np.eye(3))]
    out += [Orientation("sphere", rotation_up(d)) for d in fibonacci_directions(n)]
    return out + list(user)


def read_rotations(path: Path) -> list[Orientation]:
    """Rotations of ``--rotations FILE``: one a line, either 9 numbers (a rotation matrix, row
    by row: part frame -> build frame) or 3 (the part's direction that is to point up); blank
    lines and ``#`` comments skipped; numbers separated by spaces or commas."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise PlannerError(f"--rotations {path}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise PlannerError(f"--rotations {path}: not readable as text ({exc.__class__.__name__})") from None
    out = []
    for n, line in enumerate(lines, 1):
        text = line.split("#", 1)[0].replace(",", " ").split()
        if not text:
            continue
        where = f"--rotations {path}, line {n}"
        try:
            v = np.array([float(t) for t in text])
        except ValueError:
            raise PlannerError(f"{where}: {line.strip()!r} is not numbers; expected 9 (a rotation matrix, row by "
                               "row) or 3 (the direction to point up)") from None
        if not np.isfinite(v).all():
            raise PlannerError(f"{where}: expected finite numbers")
        if v.size == 3:
            if np.linalg.norm(v) < 1e-9:
                raise PlannerError(f"{where}: the direction 0 0 0 has no direction")
            out.append(Orientation(f"user:{n}", rotation_up(v)))
        elif v.size == 9:
            r = v.reshape(3, 3)
            if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
                raise PlannerError(f"{where}: not a rotation (a proper orthonormal matrix, det +1; a mirror would "
                                   "build the part's mirror image)")
            u, _, vt = np.linalg.svd(r)  # the nearest exact rotation to what was written to 6 digits
            out.append(Orientation(f"user:{n}", u @ vt))
        else:
            raise PlannerError(f"{where}: {v.size} numbers; expected 9 (a rotation matrix, row by row) or 3 "
                               "(the direction to point up)")
    if not out:
        raise PlannerError(f"--rotations {path}: no rotation in the file")
    return out

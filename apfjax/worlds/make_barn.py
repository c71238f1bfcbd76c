"""Build ``apfjax/worlds/barn.npz`` from the BARN repository (a maintainer's tool).

``python -m apfjax.worlds.make_barn SOURCE [--out FILE]``, SOURCE a clone of the GitHub
repository Daffan/the-barn-challenge or its bare git directory. It reads the 300 static
worlds ``jackal_helper/worlds/BARN/world_N.world`` (Gazebo SDF) and their reference paths
``jackal_helper/worlds/BARN/path_files/path_N.npy`` at the checked-out commit (HEAD) and
writes one compressed numpy file. apfjax never imports this module at run time: it reads
the file it writes (:mod:`apfjax.worlds.barn`).

What the file holds (``N`` = 300 worlds; world ``i``'s rows are ``[start[i], start[i+1])``):

* ``obstacle_start`` int64 (N + 1,), offsets into the obstacle arrays;
* ``obstacle_units`` int16 (n, 2): each cylinder's centre in units of 0.075 m, odd
  integers ``k``, the centre being ``(75 * k) / 1000`` (float64). Every pose of the source
  is a six-decimal multiple of 0.075 (a grid of pitch 0.15 offset by half a cell), which
  this script checks, so ``(75 * k) / 1000``, one correctly rounded division, is exactly
  the double that the pose's text parses to;
* ``obstacle_radius`` float64 (n,): each cylinder's radius as its file gives it;
* ``path_start`` int64 (N + 1,), offsets into ``path``;
* ``path`` float64 (m, 2): the reference path in world coordinates, as the challenge's
  ``run.py`` makes it: the path file's cells converted by its ``path_coord_to_gazebo_coord``,
  the start inserted first and the goal appended last;
* ``path_length`` float64 (N,): that path's length, summed as ``run.py`` sums it;
* ``start``, ``goal`` float64 (2,): the challenge's start and goal of the static worlds;
* ``source_repository``, ``source_commit``, ``source_files``: where the data came from.
"""

from __future__ import annotations

import argparse
import io
import subprocess
import sys
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np

REPOSITORY = "Daffan/the-barn-challenge"
WORLDS = 300
WORLD_FILE = "jackal_helper/worlds/BARN/world_{}.world"
PATH_FILE = "jackal_helper/worlds/BARN/path_files/path_{}.npy"
UNIT = 0.075  # the grid's half pitch: every centre is an odd multiple of it

# The challenge's run.py, static worlds (index < 300):
#     INIT_POSITION = [-2.25, 3, 1.57]  # in world frame
#     GOAL_POSITION = [0, 10]  # relative to the initial position
INIT_POSITION = [-2.25, 3, 1.57]
GOAL_POSITION = [0, 10]


def path_coord_to_gazebo_coord(x, y):
    """A path file's cell to world coordinates, copied from the challenge's ``run.py``
    (the same function, the same operations in the same order)."""
    RADIUS = 0.075
    r_shift = -RADIUS - (30 * RADIUS * 2)
    c_shift = RADIUS + 5

    gazebo_x = x * (RADIUS * 2) + r_shift
    gazebo_y = y * (RADIUS * 2) + c_shift

    return (gazebo_x, gazebo_y)


def compute_distance(p1, p2):
    """Copied from the challenge's ``run.py``."""
    return ((p1[0] - p2[0]) ** 2 + (p1[1] - p2[1]) ** 2) ** 0.5


def reference_path(cells: np.ndarray) -> tuple[np.ndarray, float]:
    """The world's reference path and its length, as ``run.py`` computes them::

        path_array = np.load(path_file_name)
        path_array = [path_coord_to_gazebo_coord(*p) for p in path_array]
        path_array = np.insert(path_array, 0, (INIT_POSITION[0], INIT_POSITION[1]), axis=0)
        path_array = np.insert(path_array, len(path_array), (INIT_POSITION[0] + GOAL_POSITION[0], INIT_POSITION[1] + GOAL_POSITION[1]), axis=0)
        path_length = 0
        for p1, p2 in zip(path_array[:-1], path_array[1:]):
            path_length += compute_distance(p1, p2)
    """
    path_array = [path_coord_to_gazebo_coord(*p) for p in cells]
    path_array = np.insert(path_array, 0, (INIT_POSITION[0], INIT_POSITION[1]), axis=0)
    path_array = np.insert(path_array, len(path_array), (INIT_POSITION[0] + GOAL_POSITION[0], INIT_POSITION[1] + GOAL_POSITION[1]), axis=0)
    path_length = 0
    for p1, p2 in zip(path_array[:-1], path_array[1:]):
        path_length += compute_distance(p1, p2)
    return np.asarray(path_array, dtype=np.float64), float(path_length)


class Source:
    """The repository's files at HEAD, from a bare git directory or a clone."""

    def __init__(self, where: Path):
        self.where = where
        bare = (where / "HEAD").is_file() and (where / "objects").is_dir()
        self.git = ["git", f"--git-dir={where}"] if bare else ["git", "-C", str(where)]
        self.commit = subprocess.run([*self.git, "rev-parse", "HEAD"], check=True, capture_output=True, text=True).stdout.strip()
        if len(self.commit) != 40:
            raise SystemExit(f"{where}: not a git repository (git rev-parse HEAD said {self.commit!r})")
        if not bare:
            dirty = subprocess.run([*self.git, "status", "--porcelain", "--", "jackal_helper/worlds/BARN"], check=True,
                                   capture_output=True, text=True).stdout
            if dirty.strip():
                raise SystemExit(f"{where}: the BARN files differ from the commit {self.commit}; check them out clean")

    def read(self, path: str) -> bytes:
        return subprocess.run([*self.git, "show", f"{self.commit}:{path}"], check=True, capture_output=True).stdout


def units(text: str, what: str) -> int:
    """``text`` (a pose coordinate) as the odd integer ``k`` with ``(75 * k) / 1000 == float(text)``."""
    value = float(text)
    k = round(value / UNIT)
    if k % 2 != 1 or (75 * k) / 1000 != value or abs(k) > 2**15 - 1:
        raise SystemExit(f"{what}: {text!r} is not an odd multiple of {UNIT} (the grid of pitch 0.15)")
    return k


def cylinders(data: bytes, what: str) -> tuple[list[tuple[int, int]], list[float]]:
    """Every cylinder of a BARN world: (centre units, radius), in the file's order. Refuses
    anything this conversion does not know (another shape, a turned or raised pose, a state
    pose differing from the model's, collision and visual radii that differ)."""
    world = ET.parse(io.BytesIO(data)).getroot().find("world")
    state = {m.get("name"): m.find("pose").text.split() for m in world.find("state").findall("model")}
    centres, radii = [], []
    for model in world.findall("model"):
        name = model.get("name")
        if name == "ground_plane":
            continue
        if not name.startswith("unit_cylinder_"):
            raise SystemExit(f"{what}: unexpected model {name!r}")
        pose = model.find("pose").text.split()
        if len(pose) != 6 or any(float(v) != 0.0 for v in pose[2:]):
            raise SystemExit(f"{what}: {name}: pose {pose} is raised or turned")
        if state.get(name) is None or [float(v) for v in state[name]] != [float(v) for v in pose]:
            raise SystemExit(f"{what}: {name}: its state pose {state.get(name)} differs from its pose {pose}")
        shapes = [g for part in ("collision", "visual") for g in model.iter(part)]
        found = {float(g.find("geometry/cylinder/radius").text) for g in shapes if g.find("geometry/cylinder") is not None}
        if len(shapes) != 2 or len(found) != 1 or any(g.find("geometry/cylinder") is None for g in shapes):
            raise SystemExit(f"{what}: {name}: not one cylinder (collision and visual of one radius)")
        centres.append((units(pose[0], f"{what}: {name} x"), units(pose[1], f"{what}: {name} y")))
        radii.append(found.pop())
    if len(set(centres)) != len(centres):
        raise SystemExit(f"{what}: two cylinders at one place")
    return centres, radii


def build(source: Source) -> dict[str, np.ndarray]:
    obstacle_start, obstacle_units, obstacle_radius = [0], [], []
    path_start, paths, lengths = [0], [], []
    for i in range(WORLDS):
        centres, radii = cylinders(source.read(WORLD_FILE.format(i)), WORLD_FILE.format(i))
        obstacle_units += centres
        obstacle_radius += radii
        obstacle_start.append(len(obstacle_units))
        cells = np.load(io.BytesIO(source.read(PATH_FILE.format(i))), allow_pickle=False)
        if cells.ndim != 2 or cells.shape[1] != 2 or cells.dtype.kind not in "iu":
            raise SystemExit(f"{PATH_FILE.format(i)}: not an (m, 2) array of grid cells ({cells.dtype}, {cells.shape})")
        path, length = reference_path(cells)
        paths.append(path)
        lengths.append(length)
        path_start.append(path_start[-1] + len(path))
    return {
        "obstacle_start": np.array(obstacle_start, dtype=np.int64),
        "obstacle_units": np.array(obstacle_units, dtype=np.int16),
        "obstacle_radius": np.array(obstacle_radius, dtype=np.float64),
        "path_start": np.array(path_start, dtype=np.int64),
        "path": np.concatenate(paths).astype(np.float64),
        "path_length": np.array(lengths, dtype=np.float64),
        "start": np.array(INIT_POSITION[:2], dtype=np.float64),
        "goal": np.array([INIT_POSITION[0] + GOAL_POSITION[0], INIT_POSITION[1] + GOAL_POSITION[1]], dtype=np.float64),
        "source_repository": np.array(REPOSITORY),
        "source_commit": np.array(source.commit),
        "source_files": np.array(f"{WORLD_FILE.format('N')} and {PATH_FILE.format('N')}, N = 0 to {WORLDS - 1}"),
    }


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """``arrays`` as the bytes of a compressed ``.npz`` (what ``np.savez_compressed`` writes),
    with fixed member times, so that the same source always gives the same file."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=9) as archive:
        for name, array in arrays.items():
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asarray(array), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            archive.writestr(info, member.getvalue(), compresslevel=9)
    return buffer.getvalue()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m apfjax.worlds.make_barn", description=__doc__.split("\n\n")[0])
    parser.add_argument("source", type=Path, help=f"a clone of {REPOSITORY}, or its bare git directory")
    parser.add_argument("--out", type=Path, default=Path(__file__).with_name("barn.npz"), help="the file to write (default: the packaged one)")
    args = parser.parse_args(argv)
    source = Source(args.source)
    arrays = build(source)
    data = npz_bytes(arrays)
    args.out.write_bytes(data)
    counts = np.diff(arrays["obstacle_start"])
    print(f"wrote {args.out} ({len(data):,} bytes) from {REPOSITORY} at {source.commit}: {WORLDS} worlds, "
          f"{counts.min()} to {counts.max()} cylinders, reference paths {arrays['path_length'].min():.4f} to "
          f"{arrays['path_length'].max():.4f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())

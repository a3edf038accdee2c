"""Robot asset files: where the Unitree G1 lives, and its meshes made light enough to render.

DESIGN.md, "Simulation" / "G1 facts": the G1 and its three-finger grippers come from the
``robosuite-models`` wheel (MIT). We only *locate* that package with
``importlib.util.find_spec`` and read its XML/STL files; importing it would import
robosuite, which is not a dependency.

The G1 visual meshes total ~343k triangles, which makes a 64x64 camera render at only
~40-50 fps on a 2-core CPU. ``decimate_mesh`` simplifies each mesh once with
``fast_simplification`` (quadric edge collapse) to ~1.5k triangles and caches the result
as a binary STL under ``$WAMLAB_CACHE`` (default ``~/.cache/wamlab``), keyed by the hash
of the source file and the target face count. Cache files are written atomically
(temporary file in the same folder, then ``os.replace``), so parallel processes that
decimate the same mesh never see a half-written file.

``decimate_spec_meshes`` points a loaded ``mujoco.MjSpec``'s meshes at those copies
(absolute paths), and ``configure_collisions`` keeps contacts only on the parts that
are physically simulated (for the G1: arms and hands; the kinematic legs, pelvis and
torso get contype = conaffinity = 0).
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

PACKAGE = "robosuite_models"
DEFAULT_TARGET_FACES = 1500
# Bump when the decimation procedure changes: it is part of every cache key.
_DECIMATION_VERSION = "v2"


# ----------------------------------------------------------------------------- locating


@dataclass(frozen=True)
class G1Assets:
    """Absolute paths of the G1 robot and its two three-finger grippers."""

    robot_xml: Path
    left_gripper_xml: Path
    right_gripper_xml: Path


def package_root(package: str = PACKAGE) -> Path:
    """Folder of an installed package, found without importing it.

    Raises ``ModuleNotFoundError`` naming the package (and how to install it) if missing.
    """
    spec = importlib.util.find_spec(package)
    if spec is None or not spec.submodule_search_locations:
        raise ModuleNotFoundError(
            f"package {package!r} not found: the Unitree G1 assets come from the PyPI wheel "
            f"'robosuite-models' (pip install robosuite-models==1.0.0); wamlab only reads its "
            f"files and never imports it"
        )
    return Path(list(spec.submodule_search_locations)[0]).resolve()


def g1_assets(package: str = PACKAGE) -> G1Assets:
    """Paths of ``assets/robots/g1/robot.xml`` and ``assets/grippers/g1_three_finger_*``."""
    root = package_root(package) / "assets"
    assets = G1Assets(
        robot_xml=root / "robots" / "g1" / "robot.xml",
        left_gripper_xml=root / "grippers" / "g1_three_finger_left_gripper.xml",
        right_gripper_xml=root / "grippers" / "g1_three_finger_right_gripper.xml",
    )
    for field in ("robot_xml", "left_gripper_xml", "right_gripper_xml"):
        path = getattr(assets, field)
        if not path.is_file():
            raise FileNotFoundError(f"{package}: expected G1 asset {field} at {path}, not found")
    return assets


def cache_dir() -> Path:
    """wamlab's cache folder: ``$WAMLAB_CACHE`` or ``~/.cache/wamlab``."""
    return Path(os.environ.get("WAMLAB_CACHE") or Path.home() / ".cache" / "wamlab")


# ----------------------------------------------------------------------------- STL I/O


def read_stl(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a binary or ASCII STL file into shared vertices ``[V, 3]`` and faces ``[F, 3]``.

    STL stores three vertices per triangle; identical vertices are merged so the mesh is
    connected (which quadric decimation needs).
    """
    raw = Path(path).read_bytes()
    n = int.from_bytes(raw[80:84], "little") if len(raw) >= 84 else -1
    if n >= 0 and len(raw) == 84 + 50 * n:  # binary (some binary files start with "solid" too)
        rec = np.dtype([("normal", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
        corners = np.frombuffer(raw, dtype=rec, count=n, offset=84)["v"].reshape(-1, 3)
    else:
        words = raw.decode("ascii", errors="replace").split()
        idx = [i for i, w in enumerate(words) if w == "vertex"]
        if not idx:
            raise ValueError(f"{path}: not a binary or ASCII STL file")
        corners = np.array([[float(words[i + k]) for k in (1, 2, 3)] for i in idx], np.float32)
    verts, inverse = np.unique(corners, axis=0, return_inverse=True)
    faces = inverse.reshape(-1, 3)
    keep = (
        (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    )
    return verts.astype(np.float64), faces[keep].astype(np.int64)


def write_stl(path: str | os.PathLike, verts: np.ndarray, faces: np.ndarray) -> None:
    """Write a binary STL atomically (temporary file in the same folder + ``os.replace``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tri = np.asarray(verts, np.float64)[np.asarray(faces)]  # [F, 3, 3]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    rec = np.zeros(
        len(tri), np.dtype([("normal", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    )
    rec["normal"], rec["v"] = normal, tri
    header = b"wamlab decimated mesh".ljust(80, b" ") + len(tri).to_bytes(4, "little")
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(header + rec.tobytes())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


# ----------------------------------------------------------------------------- decimation


def decimate_mesh(
    src: str | os.PathLike,
    target_faces: int = DEFAULT_TARGET_FACES,
    cache: str | os.PathLike | None = None,
) -> Path:
    """Path of a cached copy of mesh ``src`` simplified to about ``target_faces`` triangles.

    The cache key is the SHA-256 of the source bytes plus ``target_faces`` (and the
    procedure's version), so an edited source or another target never reuses a stale
    file. Meshes already at or under the target are copied unchanged (re-encoded).
    """
    if target_faces < 4:
        raise ValueError(f"target_faces must be >= 4, got {target_faces}")
    src = Path(src)
    digest = hashlib.sha256(src.read_bytes()).hexdigest()[:20]
    out = (
        Path(cache or cache_dir())
        / "meshes"
        / f"{src.stem}_{digest}_f{target_faces}_{_DECIMATION_VERSION}.stl"
    )
    if out.is_file():
        return out
    verts, faces = simplify(*read_stl(src), target_faces)
    write_stl(out, verts, faces)
    return out


def simplify(
    verts: np.ndarray, faces: np.ndarray, target_faces: int
) -> tuple[np.ndarray, np.ndarray]:
    """Reduce a triangle mesh to at most ~``target_faces`` faces.

    First quadric edge collapse (``fast_simplification``), which keeps the shape well
    (its rare outlying vertices are snapped back, see ``_snap_outliers``). On some G1
    meshes (torso, ankles) it stalls several times above the target (its flip test
    refuses further collapses), so a vertex-clustering pass follows when the result is
    still over 110% of the target: vertices are merged per grid cell (cell
    size found by bisection so that the face count lands at the target), each cluster
    placed at its mean, and collapsed or duplicate faces dropped.
    """
    if len(faces) <= target_faces:
        return verts, faces
    import fast_simplification  # lazy: fast-simplification only when decimating a mesh

    original = verts
    verts, faces = fast_simplification.simplify(verts, faces, target_count=target_faces)
    verts = _snap_outliers(verts, original)
    if len(faces) <= 1.1 * target_faces:
        return verts, faces
    extent = float(np.ptp(verts, axis=0).max())
    lo, hi = extent * 1e-5, extent  # cell sizes: lo keeps too many faces, hi few enough
    for _ in range(24):
        mid = np.sqrt(lo * hi)
        if len(_cluster(verts, faces, mid)[1]) > target_faces:
            lo = mid
        else:
            hi = mid
    return _cluster(verts, faces, hi)


def _snap_outliers(verts: np.ndarray, original: np.ndarray, tol: float = 2e-3) -> np.ndarray:
    """Move decimated vertices farther than ``tol`` from every original vertex onto the nearest one.

    Quadric collapse places a merged vertex at its error quadric's minimum, which for
    nearly flat or thin regions can lie centimetres outside the part (seen on the G1
    torso: 16 of ~750 vertices, up to 2 cm out); snapping them back keeps the silhouette.
    """
    from scipy.spatial import cKDTree  # lazy: scipy.spatial only when snapping outliers

    dist, nearest = cKDTree(original).query(verts)
    out = verts.copy()
    far = dist > tol
    out[far] = original[nearest[far]]
    return out


def _cluster(verts: np.ndarray, faces: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering on a grid of ``cell`` metres (see ``simplify``)."""
    key = np.floor((verts - verts.min(axis=0)) / cell).astype(np.int64)
    _, inverse = np.unique(key, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    count = np.bincount(inverse).astype(np.float64)
    merged = (
        np.stack([np.bincount(inverse, weights=verts[:, k]) for k in range(3)], axis=1)
        / count[:, None]
    )
    new = inverse[faces]
    new = new[(new[:, 0] != new[:, 1]) & (new[:, 1] != new[:, 2]) & (new[:, 0] != new[:, 2])]
    _, first = np.unique(np.sort(new, axis=1), axis=0, return_index=True)
    return merged, new[np.sort(first)]


def mesh_source_path(spec, mesh) -> Path:
    """Absolute file of a mesh asset of a spec loaded with ``MjSpec.from_file``."""
    file = Path(mesh.file)
    if file.is_absolute():
        return file
    return (Path(spec.modelfiledir or ".") / (spec.meshdir or "") / file).resolve()


def decimate_spec_meshes(spec, target_faces: int | None = DEFAULT_TARGET_FACES, cache=None) -> int:
    """Point every file mesh of ``spec`` at its decimated cached copy (absolute path).

    Absolute paths make the spec independent of its ``meshdir`` and of where it is later
    attached. ``target_faces=None`` keeps the original meshes but still makes the paths
    absolute. Returns the total face count of the meshes used.
    """
    total = 0
    for mesh in spec.meshes:
        if not mesh.file:
            continue
        src = mesh_source_path(spec, mesh)
        if not src.is_file():
            raise FileNotFoundError(f"mesh {mesh.name!r}: file {src} not found")
        path = src if target_faces is None else decimate_mesh(src, target_faces, cache)
        mesh.file = str(path)
        if path.suffix.lower() == ".stl":
            raw = path.read_bytes()
            total += int.from_bytes(raw[80:84], "little")
    return total


def configure_collisions(spec, colliding_roots, hidden_group: int = 3) -> tuple[int, int]:
    """Keep collisions only in the subtrees of the bodies named ``colliding_roots``.

    Every collision geom (contype or conaffinity non-zero) outside those subtrees gets
    contype = conaffinity = 0. All collision geoms move to render group ``hidden_group``
    (not drawn by default), so a camera draws each mesh once, from its visual geom.
    Returns (collision geoms disabled, collision geoms kept).
    """
    import mujoco  # lazy: wamlab.cache imports this module (cache_dir) without mujoco

    keep = set()
    for name in colliding_roots:
        root = spec.body(name)
        if root is None:
            raise ValueError(f"configure_collisions: body {name!r} not in the spec")
        keep.update(b.name for b in [root, *root.find_all(mujoco.mjtObj.mjOBJ_BODY)])
    disabled = kept = 0
    for geom in spec.geoms:
        if geom.contype == 0 and geom.conaffinity == 0:
            continue
        geom.group = hidden_group
        if geom.parent.name in keep:
            kept += 1
        else:
            geom.contype = geom.conaffinity = 0
            disabled += 1
    return disabled, kept

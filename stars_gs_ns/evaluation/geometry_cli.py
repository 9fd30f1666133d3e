"""``eval-geometry``: Precision / Recall / F1 of a mesh against a reference cloud (CityGaussianV2 protocol).

A dataclass usable as a tyro subcommand; :meth:`EvalGeometry.main` loads the inputs, runs
:func:`stars_gs_ns.evaluation.geometry.evaluate_geometry`, writes ``geometry.json`` and
``geometry.png`` and prints a small table.

Crop file format (``--crop``, e.g. ``gt/meta.json``)::

    {
      "crop_polygon": [[x0, y0], [x1, y1], [x2, y2], ...],   # XY polygon, >= 3 vertices, reference frame
      "z_range": [zmin, zmax]                                   # optional, inclusive
    }

Other keys in the file are ignored, except ``"materials"`` (see below). ``crop_polygon`` may be
left out when only ``z_range`` is wanted; the XY crop is then the reference footprint, as without
``--crop``.

Per-class scores: when the reference is a ``.ply`` with an integer per-point ``material``
property (the generated scenes' ``gt/lidar.ply``), P/R/F1 are also reported per class (roof,
facade, ground, tree, other; :func:`stars_gs_ns.evaluation.geometry.material_class`) and per
material, in ``geometry.json`` ``"by_class"``. Material names come from ``"materials"``
(``{"id": "name"}``) of the ``--crop`` file, else of a ``meta.json`` next to the reference, else
the generator's table (:data:`stars_gs_ns.synthetic.aerial.MATERIALS`). Without the property
the per-class part is absent.

Every input problem raises :class:`stars_gs_ns.utils.errors.StarsDataError` (a ``ValueError``)
with a one-line message saying what is wrong and how to fix it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Optional, Tuple

import numpy as np
import trimesh

from stars_gs_ns.evaluation.geometry import (
    CLASSES,
    MAX_SAMPLES,
    evaluate_geometry,
    save_result_json,
    split_by_class,
    split_by_planarity,
    write_report_png,
)
from stars_gs_ns.synthetic.aerial import MATERIALS
from stars_gs_ns.utils.errors import StarsDataError

MESH_SUFFIXES = {".ply", ".obj", ".off", ".stl", ".gltf", ".glb"}
MAX_EXTENT_RATIO = 10.0
"""Mesh and reference whose sizes (box diagonals) differ by more than this are not in one unit."""
UNIT_FACTORS = {1000.0: "millimetres", 100.0: "centimetres", 3.28084: "feet"}
"""Mesh/reference size ratios of common unit mix-ups with a reference in metres."""
POINT_SUFFIXES = {".ply", ".pcd", ".xyz", ".xyzn", ".xyzrgb", ".pts", ".npy", ".txt", ".csv"}


def _quiet_open3d():
    import open3d as o3d

    return o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error)


def _require_file(path: Path, what: str, flag: str) -> Path:
    path = Path(path).expanduser()
    if not path.exists():
        raise StarsDataError(f"{what} file not found: {path}; pass an existing file with {flag}")
    if not path.is_file():
        raise StarsDataError(f"{what} path is not a file: {path}; pass a file (not a folder) with {flag}")
    return path


def load_points(path: Path, what: str = "reference", flag: str = "--reference") -> np.ndarray:
    """``[N, 3]`` float64 points from .ply / .pcd / .xyz / .xyzn / .xyzrgb / .pts / .npy / .txt / .csv.

    ``.npy`` holds an ``[N, >=3]`` array (extra columns ignored); ``.txt`` / ``.csv`` hold one point
    per line, x y z first (comma or whitespace separated). A mesh file gives its vertices.
    """
    path = _require_file(path, what, flag)
    suffix = path.suffix.lower()
    if suffix not in POINT_SUFFIXES:
        raise StarsDataError(
            f"unsupported {what} format '{suffix}' ({path}); convert it to one of "
            f"{', '.join(sorted(POINT_SUFFIXES))}"
        )
    try:
        if suffix == ".npy":
            arr = np.load(path, allow_pickle=False)
        elif suffix in (".txt", ".csv"):
            with open(path, encoding="utf-8") as fh:
                head = fh.readline()
            arr = np.loadtxt(path, delimiter="," if "," in head else None, ndmin=2)
        else:
            import open3d as o3d

            with _quiet_open3d():
                arr = np.asarray(o3d.io.read_point_cloud(str(path)).points)
    except Exception as err:  # noqa: BLE001 - any reader failure is a bad file for the user
        msg = " ".join(str(err).split())[:200]
        raise StarsDataError(f"cannot read {what} points from {path} ({msg}); check that the file is a valid {suffix}")
    arr = np.asarray(arr)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise StarsDataError(
            f"{what} {path} holds an array of shape {arr.shape}; it must be [N, 3] (x, y, z per row)"
        )
    arr = np.asarray(arr[:, :3], dtype=np.float64)
    arr = arr[np.isfinite(arr).all(axis=1)]
    if len(arr) == 0:
        raise StarsDataError(
            f"{what} {path} contains no readable points (empty, or not a valid {suffix}); check the file or export it again"
        )
    return arr


def load_reference(path: Path) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """``(points [N, 3], materials [N] int or None)``: :func:`load_points`, plus the per-point
    integer ``material`` property of a ``.ply`` when it has one (rows kept aligned)."""
    path = _require_file(path, "reference", "--reference")
    if path.suffix.lower() == ".ply":
        try:
            import open3d as o3d

            with _quiet_open3d():
                pcd = o3d.t.io.read_point_cloud(str(path))
            if "material" in pcd.point and "positions" in pcd.point:
                pts = pcd.point.positions.numpy().astype(np.float64).reshape(-1, 3)
                mat = pcd.point["material"].numpy().reshape(-1).astype(np.int64)
                if len(pts) and len(mat) == len(pts):
                    ok = np.isfinite(pts).all(axis=1)
                    return pts[ok], mat[ok]
        except Exception:  # noqa: BLE001 - fall back to the plain reader (its errors are clear)
            pass
    return load_points(path), None


def material_names(crop: Optional[Path], reference: Path) -> Dict[int, str]:
    """Material id -> name: ``"materials"`` of the crop file, else of ``meta.json`` beside the
    reference, else the synthetic generator's table."""
    for meta in ([Path(crop)] if crop is not None else []) + [Path(reference).expanduser().parent / "meta.json"]:
        try:
            names = json.loads(meta.read_text(encoding="utf-8")).get("materials")
            if isinstance(names, dict) and names:
                return {int(k): str(v) for k, v in names.items()}
        except (OSError, ValueError, AttributeError, TypeError):
            continue
    return dict(MATERIALS)


def load_mesh_or_points(path: Path) -> Tuple[Any, str]:
    """``((vertices [V, 3], faces [F, 3]), "mesh")`` for a mesh file, ``(points [N, 3], "points")`` otherwise.

    Meshes are read with open3d (trimesh as a fallback); a file without triangles (a point cloud,
    e.g. exported Gaussians) is used as points directly.
    """
    path = _require_file(path, "mesh", "--mesh")
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES | POINT_SUFFIXES:
        raise StarsDataError(
            f"unsupported mesh format '{suffix}' ({path}); use a mesh ({', '.join(sorted(MESH_SUFFIXES))}) "
            f"or a point cloud ({', '.join(sorted(POINT_SUFFIXES))})"
        )
    if suffix in MESH_SUFFIXES:
        verts = faces = np.zeros((0, 3))
        try:
            import open3d as o3d

            with _quiet_open3d():
                mesh = o3d.io.read_triangle_mesh(str(path))
            verts, faces = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
        except Exception:  # noqa: BLE001 - fall back to trimesh below
            pass
        if len(verts) == 0:
            try:
                loaded = trimesh.load(str(path), force="mesh", process=False)
                verts = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))))
                faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))))
            except Exception:  # noqa: BLE001 - reported as empty below
                pass
        if len(faces) > 0:
            return (np.asarray(verts, np.float64), np.asarray(faces, np.int64)), "mesh"
        pts = np.asarray(verts, np.float64).reshape(-1, 3)
        pts = pts[np.isfinite(pts).all(axis=1)]
        if len(pts) > 0:
            return pts, "points"
        if suffix not in POINT_SUFFIXES:
            raise StarsDataError(
                f"mesh {path} is empty or unreadable (no triangles, no vertices); export the mesh again "
                "or pass a point cloud (.ply/.npy) as --mesh"
            )
    return load_points(path, "mesh", "--mesh"), "points"


def _robust_box(points: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(lo [3], hi [3]) of the 1st-99th percentiles of `points` [N, 3]: a few floaters do not stretch it."""
    return np.percentile(points, 1, axis=0), np.percentile(points, 99, axis=0)


def _unit_hint(ratio: float) -> str:
    """What a mesh/reference size ratio most likely means, as a fix."""
    for factor, unit in UNIT_FACTORS.items():
        for r, (mesh_unit, ref_unit), scale in ((factor, (unit, "metres"), 1 / factor),
                                                (1 / factor, ("metres", unit), factor)):
            if abs(np.log(ratio / r)) < np.log(1.25):
                return f"the mesh looks like {mesh_unit} and the reference {ref_unit}: scale the mesh by {scale:g}"
    return "bring both into one unit and coordinate frame"


def check_extents(mesh_xyz: np.ndarray, reference: np.ndarray) -> None:
    """One-line :class:`StarsDataError` when the mesh's vertices (or points) `mesh_xyz` [M, 3] and
    the reference [N, 3] cannot be in one unit and frame: robust box diagonals differing by more
    than :data:`MAX_EXTENT_RATIO` (e.g. millimetres against metres), or boxes that do not overlap
    at all. Cheap (vertices only), so it runs before the sampling that such a pair would blow up."""
    (m_lo, m_hi), (r_lo, r_hi) = _robust_box(mesh_xyz), _robust_box(reference)
    m_diag, r_diag = float(np.linalg.norm(m_hi - m_lo)), float(np.linalg.norm(r_hi - r_lo))
    if m_diag > 0 and r_diag > 0:
        ratio = m_diag / r_diag
        if not 1 / MAX_EXTENT_RATIO <= ratio <= MAX_EXTENT_RATIO:
            raise StarsDataError(
                f"the mesh is {ratio:.4g}x the size of the reference (box diagonals {m_diag:.4g} vs {r_diag:.4g}, "
                f"more than {MAX_EXTENT_RATIO:g}x apart); {_unit_hint(ratio)}, or crop the mesh to the reference's area")
    pad = 0.05 * max(m_diag, r_diag)
    lo, hi = np.maximum(mesh_xyz.min(0), reference.min(0)), np.minimum(mesh_xyz.max(0), reference.max(0))
    if (lo > hi + pad).any():
        fmt = lambda a, b: "[" + ", ".join(f"{x:.4g}..{y:.4g}" for x, y in zip(a, b)) + "]"  # noqa: E731
        raise StarsDataError(
            f"the mesh's box {fmt(mesh_xyz.min(0), mesh_xyz.max(0))} and the reference's "
            f"{fmt(reference.min(0), reference.max(0))} do not overlap; bring the mesh into the reference's "
            "coordinate frame (a stars-gs mesh is in the COLMAP frame of its scene)")


def load_crop(path: Path) -> Tuple[Optional[np.ndarray], Optional[Tuple[float, float]]]:
    """``(crop_polygon [K, 2] or None, z_range (zmin, zmax) or None)`` from a ``meta.json`` (see module doc)."""
    path = _require_file(path, "crop", "--crop")
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise StarsDataError(f"crop file {path} is not valid JSON ({' '.join(str(err).split())}); fix the file")
    if not isinstance(meta, dict):
        raise StarsDataError(f"crop file {path} must hold a JSON object with 'crop_polygon' and/or 'z_range'")
    polygon = meta.get("crop_polygon")
    z_range = meta.get("z_range")
    if polygon is None and z_range is None:
        raise StarsDataError(
            f"crop file {path} has neither 'crop_polygon' [[x, y], ...] nor 'z_range' [zmin, zmax]; add one"
        )
    poly = None
    if polygon is not None:
        try:
            poly = np.asarray(polygon, dtype=np.float64)
        except (TypeError, ValueError):
            poly = np.zeros((0,))
        if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3 or not np.isfinite(poly).all():
            raise StarsDataError(
                f"'crop_polygon' in {path} must be a list of at least 3 [x, y] number pairs, got shape {poly.shape}"
            )
    zr = None
    if z_range is not None:
        try:
            zr_arr = np.asarray(z_range, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            zr_arr = np.zeros((0,))
        if zr_arr.shape != (2,) or not np.isfinite(zr_arr).all() or zr_arr[0] > zr_arr[1]:
            raise StarsDataError(f"'z_range' in {path} must be [zmin, zmax] with zmin <= zmax, got {z_range!r}")
        zr = (float(zr_arr[0]), float(zr_arr[1]))
    return poly, zr


@dataclass
class EvalGeometry:
    """Precision / Recall / F1 of a surface mesh against a LiDAR-like reference cloud (CityGaussianV2 protocol)."""

    mesh: Path
    """Surface mesh (.ply/.obj/.off/.stl/.glb), or a point cloud (.ply/.npy/...) used as points directly."""
    reference: Path
    """Reference point cloud (.ply/.pcd/.xyz/.npy/.txt/.csv), same coordinate frame as the mesh."""
    tau: Optional[float] = None
    """Distance threshold; default 1.5 x mean nearest-neighbour spacing of the reference."""
    crop: Optional[Path] = None
    """meta.json with "crop_polygon": [[x, y], ...] and optional "z_range": [zmin, zmax]; default: reference footprint."""
    icp: bool = False
    """Align the mesh to the reference with point-to-point ICP (max distance 3 tau) before scoring."""
    output_dir: Optional[Path] = None
    """Where geometry.json and geometry.png go (default: the mesh's folder)."""
    seed: int = 0
    """Seed of the mesh surface sampling."""
    samples: Optional[int] = None
    """Points sampled on the whole mesh, at most 200,000,000. Default: by area, --sample-density per
    tau^2 of the surface near the crop region (independent of the tessellation)."""
    sample_density: float = 64.0
    """Default mesh samples per tau^2 of surface area (64: 16 per tau/2 downsampling voxel)."""
    reference_voxel: Optional[float] = None
    """Downsample the reference at this voxel before estimating tau (the protocol's reference
    downsampling); e.g. the survey's ground sample distance. Default: the reference as is."""

    split_by_planarity: bool = False
    """Also report P/R/F1 on the low- and high-planarity halves of the reference (median split)."""
    by_class: bool = True
    """Report P/R/F1 per class (roof/facade/ground/tree/other) when the reference .ply has a
    per-point "material" property."""
    class_report: Optional[str] = None
    """Also draw geometry_CLASS.png with only one class's points: a class name, or "worst" (the
    class with the lowest F1 among those with at least 1 % of the reference points)."""

    def main(self):
        """Run the evaluation; returns the :class:`~stars_gs_ns.evaluation.geometry.GeometryResult`."""
        if self.tau is not None and not (float(self.tau) > 0 and np.isfinite(self.tau)):
            raise StarsDataError(f"--tau must be a positive distance, got {self.tau}; omit it to estimate tau")
        if self.samples is not None and int(self.samples) <= 0:
            raise StarsDataError(f"--samples must be a positive count, got {self.samples}; omit it for the default")
        if self.samples is not None and int(self.samples) > MAX_SAMPLES:
            # measured on a CPU: ~2 us per sample, and up to ~90 B per sample held at once on a mesh of large
            # faces (samples are drawn whole faces at a time): the cap is minutes and under ~20 GB
            raise StarsDataError(f"--samples {self.samples:,} is over the cap of {MAX_SAMPLES:,} (each sample costs "
                                 "~2 us and up to ~90 bytes); omit it for the area-density default or pass fewer")
        if not (float(self.sample_density) > 0 and np.isfinite(self.sample_density)):
            raise StarsDataError(f"--sample-density must be a positive number, got {self.sample_density}")
        if self.class_report is not None and self.class_report not in (*CLASSES, "worst"):
            raise StarsDataError(f"--class-report must be one of {', '.join(CLASSES)} or worst, got {self.class_report!r}")
        mesh_input, kind = load_mesh_or_points(self.mesh)
        reference, materials = load_reference(self.reference)
        check_extents(mesh_input[0] if kind == "mesh" else mesh_input, reference)
        if not self.by_class:
            materials = None
        polygon, z_range = (None, None) if self.crop is None else load_crop(self.crop)
        names = material_names(self.crop, self.reference) if materials is not None else None
        try:
            result = evaluate_geometry(
                mesh_input, reference, tau=self.tau, crop_polygon=polygon, z_range=z_range,
                icp=self.icp, seed=self.seed, n_samples=self.samples, sample_density=float(self.sample_density),
                reference_voxel=self.reference_voxel, reference_labels=materials, material_names=names,
            )
        except ValueError as err:
            raise StarsDataError(str(err)) from err

        out_dir = Path(self.output_dir) if self.output_dir is not None else Path(self.mesh).expanduser().parent
        extra: Dict[str, Any] = {
            "mesh": str(self.mesh),
            "mesh_input": kind,
            "reference": str(self.reference),
            "crop_file": None if self.crop is None else str(self.crop),
        }
        if self.split_by_planarity:
            result.by_planarity = split_by_planarity(result)
        result.by_class = split_by_class(result)
        title = f"{Path(self.mesh).name} vs {Path(self.reference).name}"
        class_png = None
        if self.class_report is not None and result.by_class:
            cls = worst_class(result.by_class) if self.class_report == "worst" else self.class_report
            if cls in result.by_class["classes"]:
                class_png = write_report_png(result, out_dir / f"geometry_{cls}.png", title=title, only_class=cls)
                extra["class_report"] = {"class": cls, "png": str(class_png)}
        json_path = save_result_json(result, out_dir / "geometry.json", extra=extra)
        png_path = write_report_png(result, out_dir / "geometry.png", title=title)

        rows = [
            ("precision", f"{result.precision:.4f}"),
            ("recall", f"{result.recall:.4f}"),
            ("F1", f"{result.f1:.4f}"),
            ("tau", f"{result.tau:.5g}" + (" (estimated)" if result.tau_estimated else "")),
            ("mesh points", f"{result.n_mesh:,} ({kind}, {result.n_mesh_input:,} before crop/downsample)"),
            ("reference points", f"{result.n_reference:,} ({result.n_reference_input:,} before crop/downsample)"),
            ("crop", result.crop + ("" if result.z_range is None else f", z in [{result.z_range[0]:g}, {result.z_range[1]:g}]")),
            ("icp", "on" if result.icp else "off"),
            ("seconds", f"{result.seconds.get('total', 0.0):.1f}"),
            ("json", str(json_path)),
            ("report", str(png_path)),
        ]
        if class_png is not None:
            rows.append((f"report ({extra['class_report']['class']})", str(class_png)))
        for half, r in (result.by_planarity or {}).items():
            rows.insert(3, (f"{half} planarity", f"P {r['precision']:.4f}  R {r['recall']:.4f}  F1 {r['f1']:.4f}  "
                                                 f"({r['n_reference']:,} reference points)"))
        width = max(len(k) for k, _ in rows)
        print("\ngeometry (CityGaussianV2 protocol)")
        for key, value in rows:
            print(f"  {key:<{width}}  {value}")
        if result.by_class:
            print("\n" + class_table(result.by_class))
        return result


def worst_class(by_class: Dict[str, Any], min_share: float = 0.01) -> Optional[str]:
    """The class with the lowest F1 among those with at least ``min_share`` of the reference points."""
    classes = by_class.get("classes", {})
    total = sum(c["n_reference"] for c in classes.values()) or 1
    ranked = [(c["f1"], name) for name, c in classes.items() if c["n_reference"] >= min_share * total]
    return min(ranked)[1] if ranked else None


def class_table(by_class: Dict[str, Any]) -> str:
    """The per-class table that ``eval geometry`` prints."""

    def f(v):
        return "    -" if v is None else f"{v:.3f}"

    grouping = by_class.get("grouping", {})
    lines = ["  by class     P      R      F1     reference  mesh     materials"]
    for name, c in by_class.get("classes", {}).items():
        lines.append(f"  {name:<9} {f(c['precision'])}  {f(c['recall'])}  {f(c['f1'])}  {c['n_reference']:>9,}  "
                     f"{c['n_mesh']:>7,}  {', '.join(grouping.get(name, []))}")
    return "\n".join(lines)


def score_mesh(scene: Path, mesh: Path, output_dir: Path, seed: int = 0, split_by_planarity: bool = False,
               class_report: Optional[str] = None, tau: Optional[float] = None):
    """P/R/F1 of `mesh` against a generated scene's LiDAR (writes geometry.json/png to output_dir),
    also per class (roof, facade, ground, tree, other: `result.by_class`); `class_report` ("worst" or a
    class) also draws that class's errors (geometry_CLASS.png). `tau`: the distance threshold;
    default the paper protocol's, estimated from the LiDAR. The result's
    ``distance_quantiles()`` gives the distances' percentiles both ways."""

    meta = json.loads((scene / "gt" / "meta.json").read_text())
    # tau from the LiDAR thinned to the images' ground sample distance: a surface cannot be
    # resolved finer than a pixel on the ground, however dense the reference is
    return EvalGeometry(
        mesh=mesh, reference=scene / "gt" / "lidar.ply", crop=scene / "gt" / "meta.json",
        output_dir=output_dir, seed=seed, reference_voxel=float(meta["gsd_m"]), split_by_planarity=split_by_planarity,
        class_report=class_report, tau=tau,
    ).main()

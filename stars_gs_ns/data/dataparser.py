"""COLMAP dataparser for STARS-GS (``stars-colmap``), built on nerfstudio 1.1.5's ``ColmapDataParser``.

Differences from nerfstudio's ``colmap`` dataparser:

* every SfM point keeps its COLMAP ``point3D_id`` and track length; they are returned in
  ``DataparserOutputs.metadata`` as ``points3D_ids`` / ``points3D_track_length`` (int64 [P]), aligned
  with nerfstudio's ``points3D_xyz`` / ``points3D_rgb`` / ``points3D_error`` / ``points3D_num_points2D``
  (and ``points3D_image_ids`` / ``points3D_points2D_xy`` when ``max_2D_matches_per_3D_point != 0``);
* points with track length < ``tau_track`` are dropped (all per-point arrays filtered together);
* the structure features of those points (robust normals, planarity, curvature) and the scene
  diagonal, as tensors the model seeds its Gaussians from: a partition's with ``partition``, else
  computed from the COLMAP model (:mod:`stars_gs_ns.data.seed_features`);
* the model folder is auto-detected (``colmap/sparse/0``, ``sparse/0``, ``sparse``), binary or text;
* downscaled image folders (``images_N``) are created without prompting (atomically: written to a
  temporary folder, then renamed);
* 16-bit PNG images (which nerfstudio reads as black or noise) are read from an 8-bit copy,
  ``images_8bit/``, written the same way (:mod:`stars_gs_ns.data.bit_depth`);
* dataset problems raise :class:`~stars_gs_ns.utils.errors.StarsDataError` with a one-line fix; the
  model is validated before it is read (:mod:`stars_gs_ns.partition.colmap_check`: truncated / zero-byte
  ``.bin`` files, focal length or image size <= 0, fewer than 2 registered images, image files that do
  not open or differ in size from their camera), and points with NaN / inf coordinates are dropped with
  a message that counts them.

Points are returned in nerfstudio's frame ``p' = s * (T @ [p; 1])``; see :mod:`stars_gs_ns.data.transforms`
to map them (or meshes) back to the COLMAP frame with ``dataparser_transforms.json``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
import struct
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Tuple, Type

import numpy as np
import torch
from PIL import Image

from nerfstudio.data.dataparsers.colmap_dataparser import (
    MAX_AUTO_RESOLUTION,
    ColmapDataParser,
    ColmapDataParserConfig,
)
from nerfstudio.data.utils import colmap_parsing_utils as colmap_utils
from nerfstudio.utils.rich_utils import CONSOLE

from stars_gs_ns.data.bit_depth import SUFFIX, ensure_8bit_copy, sixteen_bit_pngs
from stars_gs_ns.data.seed_features import (
    DIAGONAL,
    FEATURE_KEYS,
    FEATURE_KNN,
    FEATURE_R_MAX_FRACTION,
    KNOWN,
    SOURCE,
    add_point_features,
)
from stars_gs_ns.partition.colmap_check import (
    check_cameras,
    check_images,
    check_min_images,
    check_model_files,
    check_unique_names,
)
from stars_gs_ns.partition.io import model_format
from stars_gs_ns.utils.errors import StarsDataError

# Model folders tried (relative to --data) when colmap_path is left at its default.
COLMAP_PATH_CANDIDATES: Tuple[Path, ...] = (Path("colmap/sparse/0"), Path("sparse/0"), Path("sparse"))
DEFAULT_COLMAP_PATH = Path("colmap/sparse/0")
# tau_track on the command line: dataparser flags go, un-prefixed, after the dataparser subcommand.
TAU_TRACK_CLI = "ns-train stars-gs --data {data} stars-colmap --tau-track {tau}"


@dataclass
class StarsColmapDataParserConfig(ColmapDataParserConfig):
    """nerfstudio's COLMAP dataparser plus SfM point ids / track lengths, a track filter,
    model-folder auto-detection and non-interactive image downscaling."""

    _target: Type = field(default_factory=lambda: StarsColmapDataParser)
    """target class to instantiate"""
    colmap_path: Path = DEFAULT_COLMAP_PATH
    """COLMAP model folder relative to the data path. If left at the default and that folder has no model,
    sparse/0 and sparse are tried too (binary or text models)."""
    tau_track: int = 5
    """Keep only SfM points observed in at least this many images (COLMAP track length); 0 or 1 keeps all."""
    partition: Optional[Path] = None
    """A partition folder (`stars-gs partition`): its robust normals, planarity and curvature are the
    features of the SfM points it holds (matched by COLMAP point id; the model gives the others kNN
    features) and its whole site's diagonal is the scene's. None: the features are computed from the
    COLMAP model (the same values). `--pipeline.model.partition` is forwarded here."""
    point_features: bool = True
    """Compute (or read from `partition`) the SfM points' seed features; off for a model that reads
    none of them (nerfstudio's splatfacto through this dataparser), so its start-up skips the kNN."""
    feature_knn: int = FEATURE_KNN
    """Neighbours of the points' features computed from the COLMAP model (the model's feature_knn is
    forwarded here)."""
    feature_r_max_fraction: float = FEATURE_R_MAX_FRACTION
    """Their neighbourhood radius as a share of the scene diagonal (the model's is forwarded here)."""

    def __post_init__(self) -> None:
        if isinstance(self.tau_track, bool) or int(self.tau_track) != self.tau_track or self.tau_track < 0:
            raise StarsDataError(f"--tau-track must be an integer >= 0 (0 or 1 keeps every point), got {self.tau_track}")
        df = self.downscale_factor
        if df is not None and (int(df) != df or df < 1):
            raise StarsDataError(f"--downscale-factor must be an integer >= 1, got {df}; pass 1, 2, 4, ... or leave it unset")


def _scaled_size(w: int, h: int, factor: int, mode: str) -> Tuple[int, int]:
    rnd = {"floor": math.floor, "round": round, "ceil": math.ceil}[mode]
    return int(rnd(w / factor)), int(rnd(h / factor))


class StarsColmapDataParser(ColmapDataParser):
    """See the module docstring. Config: :class:`StarsColmapDataParserConfig`."""

    config: StarsColmapDataParserConfig

    def __init__(self, config: StarsColmapDataParserConfig):
        super().__init__(config)
        self._model_dir: Optional[Path] = None
        self._point_features: Optional[Dict] = None  # computed once for the train and eval splits

    @property
    def model_dir(self) -> Optional[Path]:
        """The COLMAP model folder actually used (set once outputs were generated)."""
        return self._model_dir

    # ------------------------------------------------------------------ paths / checks
    def _resolve_colmap_path(self) -> Tuple[Path, Path]:
        """(model folder, colmap_path value that selects it). An explicit colmap_path is used as given."""
        data = self.config.data
        given = Path(self.config.colmap_path)
        candidates = list(COLMAP_PATH_CANDIDATES) if given == DEFAULT_COLMAP_PATH else [given]
        tried = []
        for cand in candidates:
            folder = data / cand
            tried.append(str(folder))
            if model_format(folder) is not None:
                if (folder / "cameras.bin").is_file() and (folder / "cameras.txt").is_file():
                    CONSOLE.log(
                        f"[yellow]{folder} holds both binary and text COLMAP files; nerfstudio reads cameras/images "
                        "from the .txt and points3D from the .bin files, so make sure they agree."
                    )
                if cand != given:
                    CONSOLE.log(f"Using COLMAP model {folder} (auto-detected)")
                return folder, cand
        if len(candidates) == 1:
            raise StarsDataError(
                f"No COLMAP model (cameras/images/points3D .bin or .txt) in {tried[0]}; "
                f"fix --colmap-path (relative to --data {data}) or leave it unset to auto-detect "
                f"{', '.join(str(c) for c in COLMAP_PATH_CANDIDATES)}."
            )
        raise StarsDataError(
            f"No COLMAP model found under {data}: tried {', '.join(tried)}; run COLMAP (or ns-process-data) first, "
            "or pass --colmap-path with the folder (relative to --data) that holds "
            "cameras/images/points3D .bin or .txt."
        )

    def _check_images_folder(self) -> None:
        img_dir = self.config.data / self.config.images_path
        if img_dir.is_dir():
            return
        df = self.config.downscale_factor
        if df is not None and df > 1 and (img_dir.parent / f"{img_dir.name}_{df}").is_dir():
            return  # only the downscaled copy is needed
        if df is None:  # e.g. a scene shipped with images_2/ only: use the finest copy
            suffixes = (p.name[len(img_dir.name) + 1:] for p in img_dir.parent.glob(f"{img_dir.name}_*") if p.is_dir())
            factors = sorted(int(s) for s in suffixes if s.isdigit() and int(s) > 1)
            if factors:
                self.config = dataclasses.replace(self.config, downscale_factor=factors[0])
                CONSOLE.log(f"{img_dir} does not exist; using {img_dir.name}_{factors[0]} (downscale factor {factors[0]})")
                return
        raise StarsDataError(
            f"Images folder {img_dir} does not exist; put the images the COLMAP model was built from there "
            f"or pass --images-path (relative to --data {self.config.data})."
        )

    def _use_8bit_copy(self) -> None:
        """Read the images from an 8-bit copy of the folder when it holds 16-bit PNGs, which nerfstudio
        would decode as black or noise (:mod:`stars_gs_ns.data.bit_depth`)."""
        img_dir = self.config.data / self.config.images_path
        if not img_dir.is_dir():
            return
        sixteen = sixteen_bit_pngs(img_dir)
        if not sixteen:
            return
        dst = ensure_8bit_copy(img_dir)
        CONSOLE.log(f"{len(sixteen)} image(s) in {img_dir} are 16-bit PNGs (e.g. {sixteen[0]}); "
                    f"reading the 8-bit copies in {dst}")
        images_path = Path(self.config.images_path)
        self.config = dataclasses.replace(self.config, images_path=images_path.with_name(images_path.name + SUFFIX))

    # ------------------------------------------------------------------ overrides
    def _generate_dataparser_outputs(self, split: str = "train", **kwargs):
        data = self.config.data
        if not data.is_dir():
            raise StarsDataError(f"Data folder {data} does not exist; pass --data with the scene folder.")
        if self.config.downscale_factor is not None and self.config.downscale_factor < 1:
            raise StarsDataError(
                f"downscale_factor must be >= 1, got {self.config.downscale_factor}; "
                "pass --downscale-factor 1, 2, 4, ..."
            )
        model_dir, colmap_path = self._resolve_colmap_path()
        self._model_dir = model_dir
        check_model_files(model_dir)
        self._check_images_folder()
        self._use_8bit_copy()
        # Work on a copy so the caller's config object keeps what the user wrote.
        self.config = dataclasses.replace(self.config, colmap_path=colmap_path)
        return super()._generate_dataparser_outputs(split, **kwargs)

    def _get_all_images_and_cameras(self, recon_dir: Path):
        try:
            meta = super()._get_all_images_and_cameras(recon_dir)
        except AssertionError as exc:
            msg = str(exc)
            if "No images found" in msg:
                meta = {"frames": []}
            elif "Multiple camera models" in msg:
                raise StarsDataError(
                    f"COLMAP model {recon_dir} mixes camera models; nerfstudio needs one camera model for all images: "
                    "re-run COLMAP with a single camera model (e.g. --ImageReader.camera_model OPENCV)."
                ) from exc
            else:
                raise
        except (struct.error, ValueError, IndexError, UnicodeDecodeError) as exc:  # text files the check cannot walk
            raise StarsDataError(
                f"could not read the COLMAP model in {recon_dir} ({' '.join(str(exc).split())[:120]}); "
                "re-export the model from COLMAP (colmap model_converter) or re-run the mapper"
            ) from exc
        frames = meta.get("frames", [])
        if len(frames) == 0:
            raise StarsDataError(
                f"COLMAP model {recon_dir} has no registered images; "
                "re-run COLMAP mapping (check that features matched) "
                "or point --colmap-path at a model with registered images."
            )
        check_min_images(len(frames), recon_dir)
        img_dir = Path((self.config.data / self.config.images_path).as_posix())
        check_unique_names([Path(f["file_path"]).relative_to(img_dir).as_posix() for f in frames], recon_dir)
        ext = "bin" if (recon_dir / "cameras.bin").is_file() else "txt"
        check_cameras({i: ("PINHOLE", f["w"], f["h"], (f["fl_x"], f["fl_y"])) for i, f in enumerate(frames)},
                      recon_dir / f"cameras.{ext}")
        self._check_frame_files([Path(f["file_path"]) for f in frames], [(int(f["w"]), int(f["h"])) for f in frames])
        return meta

    def _check_frame_files(self, files: List[Path], sizes: Optional[List[Tuple[int, int]]] = None) -> None:
        """Every image exists; with ``sizes`` (camera width, height per file) the full-resolution images
        also open and have their camera's size (headers only; a downscaled-only copy is not checked)."""
        img_dir = self.config.data / self.config.images_path
        df = self.config.downscale_factor
        if img_dir.is_dir():
            root, check = img_dir, files
        else:  # only images_N exists (checked in _check_images_folder)
            root = img_dir.parent / f"{img_dir.name}_{df}"
            check = [root / f.relative_to(img_dir) for f in files]
        missing = [f for f in check if not f.is_file()]
        if missing:
            raise StarsDataError(
                f"{len(missing)} of {len(files)} images of the COLMAP model are missing from {root} "
                f"(e.g. {missing[0].name}); copy them there or fix --images-path."
            )
        if sizes is not None and root == img_dir:
            check_images(check, sizes)

    def _load_3D_points(self, colmap_path: Path, transform_matrix: torch.Tensor, scale_factor: float):
        fmt = model_format(colmap_path) or ("bin" if (colmap_path / "points3D.bin").exists() else "txt")
        if fmt == "bin":
            points = colmap_utils.read_points3D_binary(colmap_path / "points3D.bin")
        else:
            points = colmap_utils.read_points3D_text(colmap_path / "points3D.txt")
        n_read = len(points)
        ids_read = list(points.keys())
        bad = [pid for pid, p in points.items() if not np.isfinite(p.xyz).all()]
        if bad and len(bad) < n_read:
            points = {pid: p for pid, p in points.items() if np.isfinite(p.xyz).all()}
            CONSOLE.log(f"[yellow]{colmap_path}: dropped {len(bad)} of {n_read} SfM points with NaN / inf coordinates")
        elif bad:
            raise StarsDataError(f"all {n_read} SfM points in {colmap_path} have NaN / inf coordinates; "
                                 "re-run COLMAP triangulation, or pass --load-3D-points False")
        n = len(points)
        ids = np.fromiter(points.keys(), dtype=np.int64, count=n)
        track = np.fromiter((len(p.image_ids) for p in points.values()), dtype=np.int64, count=n)
        tau = int(self.config.tau_track)
        if n == 0:
            raise StarsDataError(
                f"COLMAP model {colmap_path} has no 3D points; re-run COLMAP mapping/triangulation, "
                "or pass --load-3D-points False to start without SfM points."
            )
        keep = track >= tau
        kept = int(keep.sum())
        if kept == 0:
            raise StarsDataError(
                f"No SfM points left after the track filter: all {n} points in {colmap_path} have track length < "
                f"tau_track={tau} (longest track: {int(track.max())}); lower the threshold, e.g. "
                f"`{TAU_TRACK_CLI.format(data=self.config.data, tau=max(int(track.max()), 1))}` "
                "(or tau_track= in Python)."
            )

        if self.config.max_2D_matches_per_3D_point != 0:
            # Rare path: let nerfstudio build its padded 2D-match arrays (re-reads the files, same order).
            out = super()._load_3D_points(colmap_path, transform_matrix, scale_factor)
            if bad:  # drop the non-finite points it read again
                finite = torch.from_numpy(np.array([pid not in set(bad) for pid in ids_read], bool))
                out = {k: (v[finite] if torch.is_tensor(v) and v.ndim >= 1 and v.shape[0] == n_read else v)
                       for k, v in out.items()}
        else:
            out = self._points_metadata(points, transform_matrix, scale_factor)
        out = {k: (v[torch.from_numpy(keep)] if torch.is_tensor(v) and v.ndim >= 1 and v.shape[0] == n else v)
               for k, v in out.items()}
        out["points3D_ids"] = torch.from_numpy(ids[keep])
        out["points3D_track_length"] = torch.from_numpy(track[keep])
        # COLMAP -> training-frame rotation: directions (e.g. a partition's robust normals) map with it
        out["colmap_to_ns_rotation"] = transform_matrix[:3, :3].detach().clone().float()
        out["colmap_model_dir"] = Path(colmap_path)  # where the features come from, and a partition's check
        CONSOLE.log(f"Kept {kept} of {n} SfM points with track length >= {tau} from {colmap_path}")
        if self.config.point_features:
            self._add_point_features(out)
        return out

    def _add_point_features(self, out: Dict) -> None:
        """The points' seed features into `out` (`seed_features.add_point_features`), computed once for
        the train and eval splits."""
        cached = self._point_features
        if cached is not None and torch.equal(cached["points3D_ids"], out["points3D_ids"]):
            out.update(cached)
            return
        cfg = self.config
        add_point_features(out, cfg.partition, knn=cfg.feature_knn, r_max_fraction=cfg.feature_r_max_fraction)
        self._point_features = {k: out[k] for k in ("points3D_ids", KNOWN, DIAGONAL, SOURCE, *FEATURE_KEYS.values())}

    @staticmethod
    def _points_metadata(points: Dict, transform_matrix: torch.Tensor, scale_factor: float) -> Dict[str, torch.Tensor]:
        """nerfstudio's per-point metadata (same keys, dtypes and frame) from already-read points."""
        vals = list(points.values())
        xyz = torch.from_numpy(np.array([p.xyz for p in vals], dtype=np.float32).reshape(-1, 3))
        xyz_h = torch.cat([xyz, torch.ones_like(xyz[:, :1])], dim=-1)
        xyz_ns = (xyz_h @ transform_matrix.T.to(xyz.dtype)) * scale_factor
        return {
            "points3D_xyz": xyz_ns,
            "points3D_rgb": torch.from_numpy(np.array([p.rgb for p in vals], dtype=np.uint8).reshape(-1, 3)),
            "points3D_error": torch.from_numpy(np.array([p.error for p in vals], dtype=np.float32).reshape(-1)),
            "points3D_num_points2D": torch.tensor([len(p.image_ids) for p in vals], dtype=torch.int64),
        }

    # ------------------------------------------------------------------ downscaling (never prompts)
    def _setup_downscale_factor(
        self, image_filenames: List[Path], mask_filenames: List[Path], depth_filenames: List[Path]
    ):
        if self._downscale_factor is None:
            if self.config.downscale_factor is None:
                first = next(iter(image_filenames))
                with Image.open(first) as im:
                    max_res = max(im.size)
                df = 1
                while max_res / df > MAX_AUTO_RESOLUTION:
                    df *= 2
                CONSOLE.log(f"Using image downscale factor {df} (max side {max_res}px -> <= {MAX_AUTO_RESOLUTION}px)")
            else:
                df = int(self.config.downscale_factor)
            self._downscale_factor = df
            if df > 1:
                self._ensure_downscaled(self.config.data / self.config.images_path, image_filenames, df, False)
                if mask_filenames:
                    assert self.config.masks_path is not None
                    self._ensure_downscaled(self.config.data / self.config.masks_path, mask_filenames, df, True)
                if depth_filenames:
                    assert self.config.depths_path is not None
                    self._ensure_downscaled(self.config.data / self.config.depths_path, depth_filenames, df, True)
        # nerfstudio maps the file names to the *_N folders (and skips its prompt since the factor is set).
        return super()._setup_downscale_factor(image_filenames, mask_filenames, depth_filenames)

    def _ensure_downscaled(self, src_root: Path, files: List[Path], factor: int, nearest: bool) -> None:
        dst_root = src_root.parent / f"{src_root.name}_{factor}"
        rel = [f.relative_to(src_root) for f in files]
        if dst_root.is_dir():
            missing = [r for r in rel if not (dst_root / r).is_file()]
            if missing:
                raise StarsDataError(
                    f"{dst_root} exists but lacks {len(missing)} of {len(rel)} files (e.g. {missing[0]}); "
                    f"delete {dst_root} so it is regenerated from {src_root}, or add the missing files."
                )
            return
        if not src_root.is_dir():
            raise StarsDataError(
                f"Cannot create {dst_root}: source folder {src_root} does not exist; add it or fix the path options."
            )
        mode = self.config.downscale_rounding_mode
        CONSOLE.log(f"Creating {dst_root} from {len(files)} files in {src_root} (1/{factor}, {mode} rounding)...")
        try:
            tmp = Path(tempfile.mkdtemp(prefix=f".{dst_root.name}.tmp-", dir=dst_root.parent))
        except OSError as exc:
            raise StarsDataError(
                f"Cannot create {dst_root} ({exc.strerror}); make {dst_root.parent} writable, create {dst_root.name} "
                f"yourself, or pass --downscale-factor 1."
            ) from exc
        resample = Image.Resampling.NEAREST if nearest else Image.Resampling.LANCZOS

        def work(r: Path) -> None:
            out = tmp / r
            out.parent.mkdir(parents=True, exist_ok=True)
            with Image.open(src_root / r) as im:
                im.load()
                size = _scaled_size(im.width, im.height, factor, mode)
                small = im.resize(size, resample=resample)
                kwargs = {}
                if out.suffix.lower() in (".jpg", ".jpeg"):
                    kwargs["quality"] = 95
                    if "exif" in im.info:
                        kwargs["exif"] = im.info["exif"]
                small.save(out, format=im.format, **kwargs)

        try:
            with ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 1)) as pool:
                list(pool.map(work, rel))
            try:
                os.rename(tmp, dst_root)
            except OSError:
                if not dst_root.is_dir():
                    raise
                # another process created it meanwhile: keep theirs
                shutil.rmtree(tmp, ignore_errors=True)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        CONSOLE.log(f"[bold green]Created {dst_root}")

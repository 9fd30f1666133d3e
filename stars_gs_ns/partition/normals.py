"""Multi-view normals of SfM points and their fusion with the structure normal (numpy; torch only for
the optional Depth Anything V2 prior; no nerfstudio).

One interface, :func:`view_normals`, gives a world-frame unit normal N_{P,i} for every observation i of
every point (the rows of the CSR tracks of :class:`PointSet`), from one of three sources:

``view-direction`` (the default, and the fallback when no prior is given)
    N_{P,i} = unit vector from the point to the centre of camera i. This is not a surface normal but the
    direction the point is seen from; its weighted mean is a sound orientation hint (a visible surface
    faces its cameras) and a rough normal for surfaces seen head-on (nadir views of roofs and ground),
    but it is biased towards the cameras on slanted surfaces and facades.
``normal-maps:DIR``
    Precomputed normal maps from any tool. One file per image, named after the image path relative to
    ``images/`` with its extension replaced: ``DIR/<name without extension>.npy`` (float32/float16
    [H, W, 3]) or ``DIR/<name without extension>.png`` (8-bit RGB: n = rgb / 127.5 - 1; 16-bit:
    n = v / 32767.5 - 1). Normals are unit vectors in the **camera frame, OpenCV axes** (x right,
    y down, z forward; a surface facing the camera has n_z < 0). Maps in OpenGL axes (y up, z backwards)
    convert with (x, -y, -z). Any resolution with the image's aspect ratio: pixel (col, row) of a W' x H'
    map covers image pixels [col, col + 1) * W / W' (nearest lookup). Zero / non-finite entries mean
    "no normal". Every registered image needs a map (a missing one is an error).
``depth-anything-v2:CHECKPOINT``
    Depth Anything V2 run on ``images_dir`` from a **local** checkpoint (nothing is downloaded):
    a Hugging Face folder (``config.json``, ``preprocessor_config.json``, ``model.safetensors``; needs
    ``transformers``: ``pip install stars-gs-ns[priors]``) or a reference ``depth_anything_v2_<enc>.pth``
    file (needs the ``depth_anything_v2`` package of the reference repository on the path). The raw
    prediction of each image is cached as ``<cache_dir>/<name without extension>.<kind>.npy`` (float32
    [h, w], kind ``disparity`` for relative models, ``depth`` for metric ones). Relative (affine-invariant
    inverse depth) predictions are aligned per image to the SfM depths of the image's observations
    (least squares d = a / z + b, one trimming pass) before depth -> normals (:func:`depth_to_normals`).

Sampled normals are flipped where needed to face the observing camera, so all sources agree in sign.

Fusion (:func:`fuse_normals`, the paper's formulas): w_i = 1 / (|p_i - principal point| + delta),
normalized over the observations of a point; N_view = normalize(sum_i w_i N_{P,i});
N_str = sign(N_view . e3) e3; N_P = normalize((1 - c) N_view + c N_str) with c the planarity.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Optional, Tuple, Union

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from stars_gs_ns.partition.types import PointSet, Views
from stars_gs_ns.utils.atomic import atomic_file

SOURCES = ("view-direction", "normal-maps:DIR", "depth-anything-v2:CHECKPOINT")
PRIORS_HINT = "pip install stars-gs-ns[priors]"


class PriorError(ValueError):
    """A normal prior cannot be used (missing checkpoint, files, package or images)."""


def parse_source(source: str) -> Tuple[str, Optional[str]]:
    """``"view-direction"`` -> ("view-direction", None); ``"normal-maps:DIR"`` -> ("normal-maps", DIR);
    ``"depth-anything-v2:CKPT"`` -> ("depth-anything-v2", CKPT)."""
    kind, _, arg = str(source).partition(":")
    kind = kind.strip().lower()
    if kind in ("view-direction", "view", "") and not arg:
        return "view-direction", None
    if kind in ("normal-maps", "depth-anything-v2"):
        if not arg:
            raise ValueError(f"normal source {source!r} needs a path: {kind}:PATH")
        return kind, arg
    raise ValueError(f"unknown normal source {source!r}; choose one of {', '.join(SOURCES)}")


def _unit(v: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), eps)


def _obs_points(points: PointSet) -> np.ndarray:
    """Point index [T] of every observation row."""
    return np.repeat(np.arange(len(points), dtype=np.int64), points.track_length)


# ---------------------------------------------------------------------------- sources
def view_direction_normals(points: PointSet, views: Views) -> np.ndarray:
    """[T, 3] unit vectors from each observed point to the centre of its observing camera."""
    if len(points.track_views) == 0:
        return np.zeros((0, 3))
    d = views.centers[points.track_views] - points.xyz[_obs_points(points)]
    return _unit(d)


def _face_cameras(n_world: np.ndarray, points: PointSet, views: Views) -> np.ndarray:
    to_cam = views.centers[points.track_views] - points.xyz[_obs_points(points)]
    flip = np.einsum("ti,ti->t", n_world, to_cam) < 0
    n_world = n_world.copy()
    n_world[flip] *= -1.0
    return n_world


def sample_camera_normal_maps(
    points: PointSet, views: Views, get_map: Callable[[int], Tuple[np.ndarray, np.ndarray]]
) -> Tuple[np.ndarray, np.ndarray]:
    """Look every observation up in the camera-frame normal map of its view.

    Args:
        get_map: view index -> (normals [h, w, 3] camera frame (OpenCV), valid [h, w] bool), any resolution
            with the image's aspect ratio.
    Returns:
        world-frame unit normals [T, 3] facing the observing camera, valid [T] bool.
    """
    T = len(points.track_views)
    out = np.zeros((T, 3))
    valid = np.zeros(T, bool)
    if T == 0:
        return out, valid
    order = np.argsort(points.track_views, kind="stable")
    tv = points.track_views[order]
    bounds = np.searchsorted(tv, np.arange(len(views) + 1))
    for v in range(len(views)):
        rows = order[bounds[v] : bounds[v + 1]]
        if len(rows) == 0:
            continue
        nmap, nvalid = get_map(v)
        h, w = nmap.shape[:2]
        xy = points.track_xy[rows]
        col = np.clip(np.floor(xy[:, 0] * (w / float(views.width[v]))).astype(np.int64), 0, w - 1)
        row = np.clip(np.floor(xy[:, 1] * (h / float(views.height[v]))).astype(np.int64), 0, h - 1)
        n_cam = np.asarray(nmap[row, col], np.float64)
        ok = nvalid[row, col] & np.all(np.isfinite(n_cam), axis=1)
        norm = np.linalg.norm(np.where(ok[:, None], n_cam, 0.0), axis=1)
        ok &= norm > 0.5
        n_cam = np.where(ok[:, None], n_cam / np.maximum(norm, 1e-12)[:, None], 0.0)
        out[rows] = n_cam @ views.w2c[v, :3, :3]  # R^T n (row vectors)
        valid[rows] = ok
    out = _face_cameras(out, points, views)
    return out, valid


def _map_stem(name: str) -> str:
    return Path(name).with_suffix("").as_posix()


def load_normal_map(path: Union[str, Path]) -> Tuple[np.ndarray, np.ndarray]:
    """A normal map in the ``normal-maps:DIR`` format -> (normals [H, W, 3] float32, valid [H, W] bool)."""
    path = Path(path)
    if path.suffix.lower() == ".npy":
        n = np.load(path).astype(np.float32)
    else:
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise PriorError(f"could not read normal map {path}")
        if raw.ndim != 3 or raw.shape[2] < 3:
            raise PriorError(f"normal map {path} must have 3 channels (RGB), got shape {raw.shape}")
        rgb = raw[:, :, 2::-1].astype(np.float32)  # BGR(A) -> RGB
        scale = 32767.5 if raw.dtype == np.uint16 else 127.5
        n = rgb / scale - 1.0
        n[np.all(raw[:, :, :3] == 0, axis=2)] = 0.0  # black = no normal
    if n.ndim != 3 or n.shape[2] != 3:
        raise PriorError(f"normal map {path} must be [H, W, 3], got shape {n.shape}")
    norm = np.linalg.norm(n, axis=2)
    valid = np.isfinite(norm) & (norm > 0.5)
    return n, valid


def normal_map_normals(points: PointSet, views: Views, folder: Union[str, Path]) -> Tuple[np.ndarray, np.ndarray]:
    """The ``normal-maps:DIR`` source (format in the module docstring)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise PriorError(f"normal-maps folder {folder} does not exist")
    files = []
    for name in views.names:
        stem = _map_stem(name)
        found = next((folder / f"{stem}{ext}" for ext in (".npy", ".png") if (folder / f"{stem}{ext}").is_file()), None)
        files.append(found)
    missing = [n for n, f in zip(views.names, files) if f is None]
    if missing:
        raise PriorError(
            f"normal-maps: no map for {len(missing)} of {len(views)} images in {folder} "
            f"(e.g. {_map_stem(missing[0])}.npy or .png)"
        )
    return sample_camera_normal_maps(points, views, lambda v: load_normal_map(files[v]))


# ---------------------------------------------------------------------------- depth -> normals
def depth_to_normals(depth: np.ndarray, K: np.ndarray, max_angle_deg: float = 87.0) -> Tuple[np.ndarray, np.ndarray]:
    """Camera-frame normals of a depth map (z-depth along the optical axis).

    Back-projects pixel centres X(u, v) = z (K^-1 [u + 0.5, v + 0.5, 1]) and takes
    n = normalize(dX/dv x dX/du) (central differences, one-sided at the border), oriented towards the
    camera (n . X < 0). Exact for planes (differences of points on a plane lie in the plane).

    Args:
        depth: [H, W] z-depth; <= 0 or non-finite = no data.
        K: [3, 3] intrinsics of this map's resolution.
        max_angle_deg: normals more oblique than this to the viewing ray are marked invalid (they come
            from depth discontinuities, not surfaces).
    Returns:
        normals [H, W, 3] float32 (OpenCV camera axes), valid [H, W] bool.
    """
    depth = np.asarray(depth, np.float64)
    H, W = depth.shape
    ok = np.isfinite(depth) & (depth > 0)
    z = np.where(ok, depth, np.nan)
    u = (np.arange(W) + 0.5 - K[0, 2]) / K[0, 0]
    v = (np.arange(H) + 0.5 - K[1, 2]) / K[1, 1]
    rays = np.stack(np.broadcast_arrays(u[None, :], v[:, None], np.ones((1, 1))), axis=-1)  # [H, W, 3]
    X = z[..., None] * rays
    dXu = np.gradient(X, axis=1) if W > 1 else np.zeros_like(X)
    dXv = np.gradient(X, axis=0) if H > 1 else np.zeros_like(X)
    n = np.cross(dXv, dXu)
    norm = np.linalg.norm(n, axis=2)
    good = ok & np.isfinite(norm) & (norm > 0)
    n = np.where(good[..., None], n / np.where(good, norm, 1.0)[..., None], 0.0)
    cos = np.einsum("hwi,hwi->hw", n, _unit(rays))
    n = np.where((cos > 0)[..., None], -n, n)
    good &= np.abs(cos) >= np.cos(np.deg2rad(max_angle_deg))
    n[~good] = 0.0
    return n.astype(np.float32), good


def align_disparity(pred: np.ndarray, z: np.ndarray, min_points: int = 10) -> Tuple[float, float]:
    """Affine fit pred ~= a / z + b of a relative (inverse-depth) prediction to metric depths z.

    Least squares, then one refit without residuals above 3 x their median absolute value. With fewer
    than ``min_points`` usable pairs or a non-positive scale, b = 0 and a = median(pred * z).
    Returns (a, b); the aligned depth is a / (pred - b).
    """
    pred, z = np.asarray(pred, np.float64), np.asarray(z, np.float64)
    ok = np.isfinite(pred) & np.isfinite(z) & (z > 0)
    pred, z = pred[ok], z[ok]
    if len(z) == 0:
        return 1.0, 0.0
    fallback = (float(np.median(pred * z)), 0.0)
    if len(z) < min_points or np.ptp(1.0 / z) <= 1e-12 * np.abs(1.0 / z).max():
        return fallback if fallback[0] > 0 else (1.0, 0.0)
    A = np.stack([1.0 / z, np.ones_like(z)], axis=1)
    keep = np.ones(len(z), bool)
    sol = None
    for _ in range(2):
        sol, *_ = np.linalg.lstsq(A[keep], pred[keep], rcond=None)
        r = np.abs(A @ sol - pred)
        mad = np.median(r[keep])
        new_keep = r <= 3.0 * mad + 1e-12
        if new_keep.sum() < min_points:
            break
        keep = new_keep
    a, b = float(sol[0]), float(sol[1])
    if not a > 0:
        return fallback if fallback[0] > 0 else (1.0, 0.0)
    return a, b


def bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``img`` [h, w] at continuous pixel coordinates (pixel centres at +0.5), clamped
    at the border."""
    h, w = img.shape[:2]
    fx = np.clip(np.asarray(x, np.float64) - 0.5, 0, w - 1)
    fy = np.clip(np.asarray(y, np.float64) - 0.5, 0, h - 1)
    x0, y0 = np.minimum(fx.astype(np.int64), w - 2 if w > 1 else 0), np.minimum(fy.astype(np.int64), h - 2 if h > 1 else 0)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    ax, ay = fx - x0, fy - y0
    top = img[y0, x0] * (1 - ax) + img[y0, x1] * ax
    bot = img[y1, x0] * (1 - ax) + img[y1, x1] * ax
    return top * (1 - ay) + bot * ay


def prediction_to_depth(pred: np.ndarray, kind: str, obs_xy: np.ndarray, obs_z: np.ndarray, width: int, height: int) -> np.ndarray:
    """z-depth [h, w] from a network prediction [h, w]: ``kind="depth"`` as is; ``"disparity"`` aligned to
    the SfM depths ``obs_z`` [N] observed at image pixels ``obs_xy`` [N, 2] (image of size width x height)."""
    pred = np.asarray(pred, np.float64)
    if kind == "depth":
        return pred
    if kind != "disparity":
        raise ValueError(f"unknown prediction kind {kind!r}")
    h, w = pred.shape
    a, b = align_disparity(bilinear(pred, obs_xy[:, 0] * (w / float(width)), obs_xy[:, 1] * (h / float(height))), obs_z)
    den = pred - b
    scale = max(np.nanmax(np.abs(pred)), 1e-12)
    return np.where(den > 1e-6 * scale, a / np.where(den > 1e-6 * scale, den, 1.0), np.nan)


def scaled_intrinsics(K: np.ndarray, width: int, height: int, w: int, h: int) -> np.ndarray:
    """Intrinsics of a w x h resampling of a width x height image (pixel-edge convention)."""
    S = np.diag([w / float(width), h / float(height), 1.0])
    return S @ K


# ---------------------------------------------------------------------------- depth anything v2
class DepthAnythingV2:
    """Depth Anything V2 from a local checkpoint; ``predict(rgb uint8 [H, W, 3]) -> (pred [h, w], kind)``.

    ``checkpoint``: a Hugging Face model folder (loaded with transformers, ``local_files_only=True``) or a
    reference ``.pth`` state dict (encoder from its name: vits / vitb / vitl / vitg; ``metric`` in the name
    selects the metric head, ``hypersim`` max depth 20 m, else 80 m). Nothing is downloaded.
    """

    _REF_CONFIGS = {
        "vits": dict(features=64, out_channels=[48, 96, 192, 384]),
        "vitb": dict(features=128, out_channels=[96, 192, 384, 768]),
        "vitl": dict(features=256, out_channels=[256, 512, 1024, 1024]),
        "vitg": dict(features=384, out_channels=[1536, 1536, 1536, 1536]),
    }

    def __init__(self, checkpoint: Union[str, Path], device: Optional[str] = None, max_side: int = 1024):
        self.checkpoint = Path(checkpoint).expanduser()
        self.max_side = int(max_side)
        check_checkpoint(self.checkpoint)
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        if self.checkpoint.is_dir():
            try:
                from transformers import AutoImageProcessor, AutoModelForDepthEstimation
            except ImportError as exc:
                raise PriorError(
                    f"depth-anything-v2 with a Hugging Face checkpoint needs transformers: {PRIORS_HINT}"
                ) from exc
            self.processor = AutoImageProcessor.from_pretrained(str(self.checkpoint), local_files_only=True)
            self.model = AutoModelForDepthEstimation.from_pretrained(str(self.checkpoint), local_files_only=True)
            self.model = self.model.to(self.device).eval()
            kind = getattr(self.model.config, "depth_estimation_type", "relative")
            self.kind = "depth" if kind == "metric" else "disparity"
            self.backend = "transformers"
        else:
            try:
                from depth_anything_v2.dpt import DepthAnythingV2 as RefModel  # reference repository code
            except ImportError as exc:
                raise PriorError(
                    f"a .pth Depth Anything V2 checkpoint needs the reference code (the depth_anything_v2 package "
                    f"of the Depth-Anything-V2 repository) on PYTHONPATH; or pass a Hugging Face checkpoint folder "
                    f"and {PRIORS_HINT}"
                ) from exc
            name = self.checkpoint.name.lower()
            enc = next((e for e in self._REF_CONFIGS if e in name), None)
            if enc is None:
                raise PriorError(f"cannot tell the encoder (vits/vitb/vitl/vitg) from the checkpoint name {name!r}")
            kw = dict(encoder=enc, **self._REF_CONFIGS[enc])
            if "metric" in name:
                kw["max_depth"] = 20.0 if "hypersim" in name else 80.0
            self.model = RefModel(**kw)
            self.model.load_state_dict(torch.load(str(self.checkpoint), map_location="cpu"))
            self.model = self.model.to(self.device).eval()
            self.kind = "depth" if "metric" in name else "disparity"
            self.backend = "reference"

    def _work_size(self, H: int, W: int) -> Tuple[int, int]:
        s = min(1.0, self.max_side / float(max(H, W)))
        return max(1, int(round(H * s))), max(1, int(round(W * s)))

    def predict(self, rgb: np.ndarray) -> Tuple[np.ndarray, str]:
        """Prediction [h, w] float32 over the whole image (longest side <= max_side) and its kind."""
        H, W = rgb.shape[:2]
        h, w = self._work_size(H, W)
        with torch.no_grad():
            if self.backend == "transformers":
                inputs = self.processor(images=Image.fromarray(rgb), return_tensors="pt").to(self.device)
                outputs = self.model(**inputs)
                post = getattr(self.processor, "post_process_depth_estimation", None)
                if post is not None:
                    pred = post(outputs, target_sizes=[(h, w)])[0]["predicted_depth"]
                else:
                    pred = F.interpolate(outputs.predicted_depth[:, None], size=(h, w), mode="bilinear", align_corners=False)[0, 0]
                pred = pred.float().cpu().numpy()
            else:
                full = self.model.infer_image(np.ascontiguousarray(rgb[:, :, ::-1]))  # BGR in, [H, W] out
                pred = cv2.resize(np.asarray(full, np.float32), (w, h), interpolation=cv2.INTER_AREA)
        return np.asarray(pred, np.float32).reshape(h, w), self.kind


def check_checkpoint(checkpoint: Union[str, Path]) -> Path:
    """``PriorError`` with instructions when the checkpoint is missing or incomplete."""
    path = Path(checkpoint).expanduser()
    where = (
        "put a Depth Anything V2 checkpoint there yourself (nothing is downloaded): a Hugging Face folder such as "
        "depth-anything/Depth-Anything-V2-Small-hf (config.json, preprocessor_config.json, model.safetensors; "
        f"{PRIORS_HINT}) or a reference depth_anything_v2_vits.pth"
    )
    if not path.exists():
        raise PriorError(f"depth-anything-v2 checkpoint not found: {path}; {where}")
    if path.is_dir() and not (path / "config.json").is_file():
        raise PriorError(f"depth-anything-v2 checkpoint folder {path} has no config.json; {where}")
    return path


def depth_anything_normals(
    points: PointSet,
    views: Views,
    checkpoint: Union[str, Path],
    images_dir: Optional[Union[str, Path]],
    cache_dir: Optional[Union[str, Path]] = None,
    device: Optional[str] = None,
    predictor: Optional[object] = None,
) -> Tuple[np.ndarray, np.ndarray]:
    """The ``depth-anything-v2:CHECKPOINT`` source (see the module docstring).

    ``cache_dir`` defaults to ``<images_dir>/../priors/depth-anything-v2-<checkpoint name>``. Images whose
    prediction is cached are not run again; the network is loaded only when one is missing.
    ``predictor`` (anything with ``predict(rgb) -> (pred, kind)``) replaces the network (tests).
    """
    ckpt = Path(checkpoint).expanduser()
    if predictor is None:
        check_checkpoint(ckpt)
    if images_dir is None:
        raise PriorError("depth-anything-v2 needs images_dir (the folder the image names are relative to)")
    images_dir = Path(images_dir)
    if not images_dir.is_dir():
        raise PriorError(f"images folder {images_dir} does not exist")
    cache = Path(cache_dir) if cache_dir is not None else images_dir.parent / "priors" / f"depth-anything-v2-{ckpt.stem}"
    model = predictor

    # SfM depth of every observation, for the alignment of relative predictions.
    obs_p = _obs_points(points)
    R = views.w2c[points.track_views, :3, :3]
    t = views.w2c[points.track_views, :3, 3]
    obs_z = np.einsum("tj,tj->t", R[:, 2, :], points.xyz[obs_p]) + t[:, 2]
    order = np.argsort(points.track_views, kind="stable")
    bounds = np.searchsorted(points.track_views[order], np.arange(len(views) + 1))

    def get_map(v: int) -> Tuple[np.ndarray, np.ndarray]:
        nonlocal model
        stem = _map_stem(views.names[v])
        hit = next((kd for kd in ("disparity", "depth") if (cache / f"{stem}.{kd}.npy").is_file()), None)
        if hit is not None:
            pred, kind = np.load(cache / f"{stem}.{hit}.npy"), hit
        else:
            img_path = images_dir / views.names[v]
            if not img_path.is_file():
                raise PriorError(f"image {img_path} not found (images_dir must hold the registered images)")
            bgr = cv2.imread(str(img_path), cv2.IMREAD_COLOR)
            if bgr is None:
                raise PriorError(f"could not read image {img_path}")
            if model is None:
                model = DepthAnythingV2(ckpt, device=device)
            pred, kind = model.predict(bgr[:, :, ::-1].copy())
            out = cache / f"{stem}.{kind}.npy"
            with atomic_file(out) as tmp:
                np.save(tmp, np.asarray(pred, np.float32))
        rows = order[bounds[v] : bounds[v + 1]]
        depth = prediction_to_depth(pred, kind, points.track_xy[rows], obs_z[rows], int(views.width[v]), int(views.height[v]))
        h, w = depth.shape
        K = scaled_intrinsics(views.K[v], int(views.width[v]), int(views.height[v]), w, h)
        return depth_to_normals(depth, K)

    return sample_camera_normal_maps(points, views, get_map)


# ---------------------------------------------------------------------------- interface
def view_normals(
    points: PointSet,
    views: Views,
    source: str = "view-direction",
    images_dir: Optional[Union[str, Path]] = None,
    cache_dir: Optional[Union[str, Path]] = None,
    device: Optional[str] = None,
) -> Tuple[np.ndarray, np.ndarray]:
    """Per-observation world normals N_{P,i} [T, 3] (unit, facing the observing camera where valid) and
    valid [T] bool, from ``source`` (``"view-direction"``, ``"normal-maps:DIR"``,
    ``"depth-anything-v2:CHECKPOINT"``; see the module docstring)."""
    kind, arg = parse_source(source)
    if kind == "view-direction":
        n = view_direction_normals(points, views)
        return n, np.linalg.norm(n, axis=1) > 0.5
    if kind == "normal-maps":
        return normal_map_normals(points, views, arg)
    return depth_anything_normals(points, views, arg, images_dir, cache_dir, device)


# ---------------------------------------------------------------------------- fusion
def view_weights(obs_xy: np.ndarray, principal_points: np.ndarray, track_offsets: np.ndarray, delta: float = 1.0, valid: Optional[np.ndarray] = None) -> np.ndarray:
    """Normalized projection weights [T]: w_i = 1 / (|p_i - pp_i| + delta), divided by their sum over the
    (valid) observations of each point. Invalid observations and empty tracks get 0."""
    obs_xy = np.asarray(obs_xy, np.float64).reshape(-1, 2)
    pp = np.asarray(principal_points, np.float64).reshape(-1, 2)
    offsets = np.asarray(track_offsets, np.int64)
    P = len(offsets) - 1
    w = 1.0 / (np.linalg.norm(obs_xy - pp, axis=1) + float(delta))
    if valid is not None:
        w = np.where(valid, w, 0.0)
    owner = np.repeat(np.arange(P), np.diff(offsets))
    total = np.bincount(owner, weights=w, minlength=P)
    return w / np.where(total[owner] > 0, total[owner], 1.0)


def fuse_normals(
    obs_normals: np.ndarray,
    obs_xy: np.ndarray,
    principal_points: np.ndarray,
    track_offsets: np.ndarray,
    e3: np.ndarray,
    planarity: np.ndarray,
    delta: float = 1.0,
    valid: Optional[np.ndarray] = None,
) -> Tuple[np.ndarray, np.ndarray]:
    """Robust normals from multi-view normals and the structure normal.

    Args:
        obs_normals: [T, 3] world normals N_{P,i}, one per observation (CSR rows of the tracks).
        obs_xy: [T, 2] observation pixels p_i.
        principal_points: [T, 2] principal point of the view of each observation.
        track_offsets: [P + 1] CSR offsets (observations of point p: rows offsets[p]:offsets[p+1]).
        e3: [P, 3] smallest-eigenvalue eigenvectors (any sign).
        planarity: [P] c in [0, 1] (clipped).
        delta: added to the pixel distance in the weights.
        valid: optional [T] bool; invalid observations get weight 0.
    Returns:
        N_view [P, 3] = normalize(sum_i w_i N_{P,i}) with w_i = 1 / (|p_i - pp_i| + delta) normalized per
        point (zeros where a point has no valid observation), and
        N_P [P, 3] = normalize((1 - c) N_view + c N_str), N_str = sign(N_view . e3) e3 (sign(0) = +1;
        N_P = unit e3 where N_view is zero).
    """
    obs_normals = np.asarray(obs_normals, np.float64).reshape(-1, 3)
    offsets = np.asarray(track_offsets, np.int64)
    P = len(offsets) - 1
    w = view_weights(obs_xy, principal_points, offsets, delta, valid)
    owner = np.repeat(np.arange(P), np.diff(offsets))
    s = np.stack([np.bincount(owner, weights=w * obs_normals[:, j], minlength=P) for j in range(3)], axis=1)
    norm = np.linalg.norm(s, axis=1)
    n_view = np.where((norm > 1e-12)[:, None], s / np.maximum(norm, 1e-12)[:, None], 0.0)
    e3 = _unit(np.asarray(e3, np.float64).reshape(-1, 3))
    c = np.clip(np.asarray(planarity, np.float64).reshape(-1), 0.0, 1.0)
    sign = np.where(np.einsum("pi,pi->p", n_view, e3) < 0, -1.0, 1.0)
    n_str = sign[:, None] * e3
    blend = (1.0 - c)[:, None] * n_view + c[:, None] * n_str
    bn = np.linalg.norm(blend, axis=1)
    n_p = np.where((bn > 1e-12)[:, None], blend / np.maximum(bn, 1e-12)[:, None], e3)
    return n_view, n_p

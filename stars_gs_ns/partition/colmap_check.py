"""Up-front checks of a COLMAP model and its images, shared by the partition loader and the dataparser.

A truncated or zero-byte model file must fail in seconds with one line naming the file and the fix,
not read as a model with focal length 0 (silently wrong), allocate gigabytes from a garbage track
length (``std::bad_alloc`` after minutes) or end in a ``struct.error``. So before any reader runs:

* :func:`check_model_files` walks the binary files (``cameras.bin``, ``images.bin``, ``points3D.bin``)
  record by record, reading only the fixed-size headers and the lengths that say how far to skip:
  every count must fit in the bytes that are left (COLMAP's layout: see the ``_check_*_bin`` helpers).
  Cameras must have width, height > 0 and a finite focal length > 0, and images must name a camera
  of ``cameras.bin``. Text models (``.txt``) are not walked; their readers' errors are wrapped by the
  callers, and :func:`check_cameras` applies the camera rules to what they read.
* :func:`check_images` compares each registered image's file header (no decoding) with its camera's
  size and names the first unreadable, mismatched or truncated file (a JPEG or PNG that does not end
  with its format's end marker is decoded fully to tell; :func:`truncated_image`).

Every error is a :class:`ColmapModelError` (a ``StarsDataError``, so a ``ValueError``) on one line.
"""

from __future__ import annotations

import math
import mmap
import struct
from pathlib import Path
from typing import Dict, Iterable, Optional, Sequence, Tuple

from PIL import Image, UnidentifiedImageError

from stars_gs_ns.utils.errors import StarsDataError

# COLMAP camera model id -> (name, number of parameters, number of focal-length parameters at the start)
CAMERA_MODELS: Dict[int, Tuple[str, int, int]] = {
    0: ("SIMPLE_PINHOLE", 3, 1), 1: ("PINHOLE", 4, 2), 2: ("SIMPLE_RADIAL", 4, 1), 3: ("RADIAL", 5, 1),
    4: ("OPENCV", 8, 2), 5: ("OPENCV_FISHEYE", 8, 2), 6: ("FULL_OPENCV", 12, 2), 7: ("FOV", 5, 2),
    8: ("SIMPLE_RADIAL_FISHEYE", 4, 1), 9: ("RADIAL_FISHEYE", 5, 1), 10: ("THIN_PRISM_FISHEYE", 12, 2),
    11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16, 2), 12: ("SIMPLE_DIVISION", 4, 1), 13: ("DIVISION", 5, 2),
    14: ("SIMPLE_FISHEYE", 3, 1), 15: ("FISHEYE", 4, 2), 16: ("EUCM", 6, 2),
}
FIX = "re-export the model from COLMAP (colmap model_converter, or File > Export model) or re-run the mapper"

_U64 = struct.Struct("<Q")
_CAMERA = struct.Struct("<iiQQ")  # camera_id, model_id, width, height (then num_params doubles)
_IMAGE = struct.Struct("<i7di")  # image_id, qvec (4), tvec (3), camera_id (then name\0, num_points2D)
_POINT = struct.Struct("<Q3d3BdQ")  # point3D_id, xyz, rgb, error, track_length (then 8 bytes per element)
_POINT2D_BYTES = 24  # x, y (doubles), point3D_id (int64)
_TRACK_BYTES = 8  # image_id, point2D_idx (int32)


class ColmapModelError(StarsDataError):
    """A COLMAP model file that is truncated, corrupt or describes impossible cameras."""


def _bad(path: Path, what: str) -> ColmapModelError:
    return ColmapModelError(f"{path} {what}; {FIX}")


def _open(path: Path):
    """(bytes-like view of the whole file, size); raises for a zero-byte file."""
    size = path.stat().st_size
    if size == 0:
        raise _bad(path, "is empty (0 bytes)")
    with open(path, "rb") as fh:
        return mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ), size


def _count(buf, size: int, path: Path, what: str, record_min: int) -> int:
    """The uint64 record count at the start of a model file, checked against the minimum bytes
    ``record_min`` per record that ``count`` records need."""
    if size < 8:
        raise _bad(path, f"is truncated ({size} bytes, less than its 8-byte {what} count)")
    n = _U64.unpack_from(buf, 0)[0]
    need = 8 + n * record_min
    if need > size:
        raise _bad(path, f"is truncated or corrupt: its header says {n:,} {what}, which need at least "
                         f"{need:,} bytes, but the file has {size:,}")
    return n


def check_cameras(cameras: Dict[int, Tuple[str, int, int, Sequence[float]]], path: Path,
                  used: Optional[Iterable[int]] = None) -> None:
    """Width, height > 0 and finite focal length(s) > 0 for each camera id -> (model name, width, height,
    params) (only the ids in ``used`` when given); ``path`` names the file in the error."""
    one_focal = {name for name, _, nf in CAMERA_MODELS.values() if nf == 1}
    for cid in sorted(cameras if used is None else set(used) & set(cameras)):
        model, w, h, params = cameras[cid]
        if not (int(w) > 0 and int(h) > 0):
            raise _bad(path, f"gives camera {cid} a size of {w}x{h} pixels")
        focal = list(params[:1] if str(model) in one_focal else params[:2])
        if not focal or not all(math.isfinite(float(f)) and float(f) > 0 for f in focal):
            raise _bad(path, f"gives camera {cid} ({model}) focal length {', '.join(f'{float(f):g}' for f in focal)}"
                             " (must be > 0)")


def _check_cameras_bin(path: Path) -> Dict[int, Tuple[str, int, int, Tuple[float, ...]]]:
    """camera id -> (model name, width, height, params) of a valid cameras.bin."""
    buf, size = _open(path)
    with buf:
        n = _count(buf, size, path, "cameras", _CAMERA.size + 8 * 2)
        out, pos = {}, 8
        for i in range(n):
            if pos + _CAMERA.size > size:
                raise _bad(path, f"is truncated in camera {i + 1} of {n}")
            cid, model_id, w, h = _CAMERA.unpack_from(buf, pos)
            if model_id not in CAMERA_MODELS:
                raise _bad(path, f"is corrupt: camera {cid} has unknown model id {model_id}")
            name, n_params, _ = CAMERA_MODELS[model_id]
            pos += _CAMERA.size
            if pos + 8 * n_params > size:
                raise _bad(path, f"is truncated in camera {i + 1} of {n}")
            out[cid] = (name, w, h, struct.unpack_from(f"<{n_params}d", buf, pos))
            pos += 8 * n_params
    check_cameras(out, path)
    return out


def _check_images_bin(path: Path, camera_ids: Optional[Iterable[int]] = None) -> int:
    """Number of images of a valid images.bin; each must name a camera of ``camera_ids`` (when given)
    and have a finite pose with a non-zero quaternion."""
    cams = None if camera_ids is None else set(camera_ids)
    buf, size = _open(path)
    with buf:
        n = _count(buf, size, path, "images", _IMAGE.size + 1 + 8)
        pos = 8
        for i in range(n):
            if pos + _IMAGE.size > size:
                raise _bad(path, f"is truncated in image {i + 1} of {n}")
            vals = _IMAGE.unpack_from(buf, pos)
            iid, pose, cid = vals[0], vals[1:8], vals[8]
            if not all(math.isfinite(v) for v in pose) or sum(q * q for q in pose[:4]) == 0:
                raise _bad(path, f"is corrupt: image {iid} has an invalid pose {tuple(round(v, 4) for v in pose)}")
            if cams is not None and cid not in cams:
                raise _bad(path, f"is corrupt or does not match cameras.bin: image {iid} uses camera {cid}, "
                                 f"which cameras.bin does not have")
            pos += _IMAGE.size
            end = buf.find(b"\x00", pos)
            if end < 0 or end + 1 + 8 > size:
                raise _bad(path, f"is truncated in image {i + 1} of {n}")
            n2d = _U64.unpack_from(buf, end + 1)[0]
            pos = end + 1 + 8 + n2d * _POINT2D_BYTES
            if pos > size:
                raise _bad(path, f"is truncated in image {i + 1} of {n} (it claims {n2d:,} keypoints)")
    return n


def _check_points3D_bin(path: Path) -> int:
    """Number of points of a valid points3D.bin (every track fits in the file)."""
    buf, size = _open(path)
    with buf:
        n = _count(buf, size, path, "points", _POINT.size)
        pos, rec, unpack = 8, _POINT.size, _POINT.unpack_from
        for i in range(n):
            if pos + rec > size:
                raise _bad(path, f"is truncated at point {i + 1:,} of {n:,}")
            track = unpack(buf, pos)[-1]
            pos += rec + track * _TRACK_BYTES
            if pos > size:
                raise _bad(path, f"is truncated or corrupt at point {i + 1:,} of {n:,} (track length {track:,})")
    return n


def check_model_files(folder: Path) -> Dict[str, int]:
    """Walk the binary model files of ``folder`` (the ones present as ``.bin``); returns the counts
    found, e.g. ``{"cameras": 1, "images": 16, "points3D": 1825}``. Raises :class:`ColmapModelError`."""
    folder = Path(folder)
    counts: Dict[str, int] = {}
    cams = None
    if (folder / "cameras.bin").is_file():
        cams = _check_cameras_bin(folder / "cameras.bin")
        counts["cameras"] = len(cams)
    if (folder / "images.bin").is_file():
        use_cams = cams if cams is not None and not (folder / "cameras.txt").is_file() else None
        counts["images"] = _check_images_bin(folder / "images.bin", None if use_cams is None else use_cams.keys())
    if (folder / "points3D.bin").is_file():
        counts["points3D"] = _check_points3D_bin(folder / "points3D.bin")
    return counts


def check_min_images(n_images: int, folder: Path) -> None:
    """At least two registered images (one view has no baseline: nothing to triangulate or scale)."""
    if n_images < 2:
        raise ColmapModelError(
            f"the COLMAP model in {folder} has {n_images} registered image(s); at least 2 are needed: "
            "re-run COLMAP mapping with more overlapping images (check that features matched)"
        )


def check_unique_names(names: Sequence[str], folder: Path) -> None:
    """Each registered image name occurs once: two views of one file would share its pixels and mask."""
    seen: Dict[str, int] = {}
    for name in names:
        seen[name] = seen.get(name, 0) + 1
    dup = sorted(n for n, c in seen.items() if c > 1)
    if dup:
        raise ColmapModelError(
            f"the COLMAP model in {folder} registers image {dup[0]!r} {seen[dup[0]]} times"
            f"{f' ({len(dup)} names repeat)' if len(dup) > 1 else ''}; each image must appear once: "
            "rename the copies (and their files) or delete the duplicate images from the model"
        )


def check_images(files: Sequence[Path], sizes: Sequence[Tuple[int, int]]) -> None:
    """Each image file opens (header only, no decoding), is ``sizes[i]`` = (width, height) pixels and
    is not truncated (:func:`truncated_image`).

    Raises :class:`ColmapModelError` naming the first unreadable, mismatched or truncated file.
    """
    for f, (w, h) in zip(files, sizes):
        try:
            with Image.open(f) as im:
                got = im.size
        except (OSError, UnidentifiedImageError, SyntaxError, ValueError) as exc:
            why = "not an image file PIL can identify" if isinstance(exc, UnidentifiedImageError) else \
                " ".join(str(exc).split())[:120]
            raise ColmapModelError(
                f"cannot read image {f} ({why}); replace it with the original "
                "image or remove it from the COLMAP model"
            ) from exc
        if tuple(got) != (int(w), int(h)):
            raise ColmapModelError(
                f"image {f} is {got[0]}x{got[1]} pixels but its COLMAP camera is {int(w)}x{int(h)}; use the images "
                "the model was built from (not resized copies), or re-run COLMAP on these images"
            )
        why = truncated_image(f)
        if why:
            raise ColmapModelError(f"cannot decode image {f} ({why}); replace it with the original image or remove "
                                   "it from the COLMAP model")


# the bytes a complete file of the format ends with (trailing padding after them is allowed)
_END_MARKERS = {b"\xff\xd8": b"\xff\xd9",  # JPEG: SOI ... EOI
                b"\x89PNG": b"IEND\xaeB`\x82"}  # PNG: the IEND chunk's type and CRC


def truncated_image(path: Path) -> Optional[str]:
    """Why a JPEG or PNG file is cut short (None when it is complete or another format). Cheap for a
    complete file: only its first and last bytes are read; a file that does not end with its format's
    end marker (a cut-off download or copy, or trailing data after the marker) is decoded fully,
    which tells the two apart."""
    with open(path, "rb") as fh:
        head = fh.read(4)
        end = next((e for start, e in _END_MARKERS.items() if head.startswith(start)), None)
        if end is None:
            return None
        fh.seek(max(0, fh.seek(0, 2) - 64))
        if fh.read().rstrip(b"\x00\r\n ").endswith(end):
            return None
    try:
        with Image.open(path) as im:
            im.load()
    except (OSError, SyntaxError, ValueError) as exc:
        return " ".join(str(exc).split())[:120] or type(exc).__name__
    return None

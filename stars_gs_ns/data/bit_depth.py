"""8-bit copies of 16-bit PNG images, which nerfstudio cannot read.

nerfstudio decodes every image with ``np.array(PIL.Image.open(f), dtype="uint8")``: PIL keeps only
the high byte of a 16-bit colour PNG and the low byte (wrapped) of a 16-bit grey one. Data that uses
fewer than 16 bits (a 12-bit camera, or 8-bit values stored as 16 bits) then trains on black or
noise. The ``stars-colmap`` dataparser therefore trains on an 8-bit copy of such an image folder,
``IMAGES_8bit/`` beside it (:func:`ensure_8bit_copy`):

* 16-bit PNGs are scaled by the bit depth the images actually use, one factor for the whole folder
  (so the views stay photometrically consistent): ``v * 255 / (2**b - 1)`` with ``b`` the smallest
  bit count >= 8 that holds the largest value of any image. Other files are linked (or copied).
* The copy records the size and mtime of every source file (``.source.json``) and is rebuilt when
  they change; it is written to a temporary folder and renamed, like the ``images_N`` copies.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import struct
import tempfile
from pathlib import Path
from typing import Dict, List, Sequence

import cv2
import numpy as np

from stars_gs_ns.utils.errors import StarsDataError
from stars_gs_ns.utils.fingerprint import file_stamp

SUFFIX = "_8bit"
SOURCE_RECORD = ".source.json"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_bit_depth(path: Path) -> int:
    """Bits per sample of a PNG from its IHDR header (0 when ``path`` is not a readable PNG)."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(26)
    except OSError:
        return 0
    if len(head) < 26 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        return 0
    return struct.unpack_from("B", head, 24)[0]


def image_files(folder: Path) -> List[str]:
    """Sorted POSIX paths, relative to ``folder``, of the files under it (hidden ones left out)."""
    folder = Path(folder)
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*")
                  if p.is_file() and not any(part.startswith(".") for part in p.relative_to(folder).parts))


def sixteen_bit_pngs(folder: Path) -> List[str]:
    """The files of ``folder`` (relative paths) that are 16-bit PNGs (headers only)."""
    return [r for r in image_files(folder) if r.lower().endswith(".png") and png_bit_depth(Path(folder) / r) == 16]


def _read16(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint16:
        raise StarsDataError(f"cannot decode the 16-bit PNG {path}; replace it with the original image")
    return img


def used_bits(max_value: int) -> int:
    """The smallest bit count >= 8 that holds ``max_value`` (8 for 0..255, 12 for 256..4095, ...)."""
    return max(8, math.ceil(math.log2(int(max_value) + 1)))


def to_8bit(img: np.ndarray, bits: int) -> np.ndarray:
    """uint8 of a uint16 image whose samples use ``bits`` bits (rounded, full range kept)."""
    scale = 255.0 / float(2 ** bits - 1)
    return np.clip(np.round(img.astype(np.float64) * scale), 0, 255).astype(np.uint8)


def _source_record(src: Path, files: Sequence[str]) -> Dict[str, dict]:
    return {r: file_stamp(src / r) for r in files}


def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def ensure_8bit_copy(src: Path) -> Path:
    """``src`` + ``_8bit``, an up-to-date 8-bit copy of the image folder ``src`` (module docstring)."""
    src = Path(src)
    dst = src.parent / f"{src.name}{SUFFIX}"
    files = image_files(src)
    record = _source_record(src, files)
    if dst.is_dir():
        try:
            if json.loads((dst / SOURCE_RECORD).read_text())["files"] == record:
                return dst
        except (OSError, ValueError, KeyError, TypeError):
            raise StarsDataError(f"{dst} exists but is not an 8-bit copy written by stars-colmap; delete it (it is "
                                 f"rebuilt from the 16-bit PNGs in {src}) or move it away") from None
    sixteen = set(sixteen_bit_pngs(src))
    bits = used_bits(max(int(_read16(src / r).max()) for r in sixteen)) if sixteen else 8
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{dst.name}.tmp-", dir=dst.parent))
    except OSError as exc:
        raise StarsDataError(f"cannot create {dst} for 8-bit copies of the 16-bit PNGs in {src} ({exc.strerror}); "
                             f"make {dst.parent} writable or convert them yourself, e.g. "
                             f"mogrify -depth 8 {src}/*.png") from exc
    try:
        for r in files:
            out = tmp / r
            out.parent.mkdir(parents=True, exist_ok=True)
            if r in sixteen:
                if not cv2.imwrite(str(out), to_8bit(_read16(src / r), bits)):
                    raise StarsDataError(f"could not write {out}")
            else:
                _link_or_copy(src / r, out)
        (tmp / SOURCE_RECORD).write_text(json.dumps({"bits": bits, "files": record}, indent=1))
        os.chmod(tmp, 0o755)  # mkdtemp makes it 0700
        if dst.is_dir():
            shutil.rmtree(dst)  # stale: its source record no longer matches
        os.rename(tmp, dst)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return dst

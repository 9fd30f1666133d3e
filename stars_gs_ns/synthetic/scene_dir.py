"""Write a generated scene into its folder without touching anything the generator did not write.

A scene folder often holds more than the scene: ``stars-gs train`` puts its run in ``DATA/stars_gs_run``
by default, and users keep notes beside the images. So a generator never replaces the whole folder.
It writes the new scene to a temporary folder next to it and records every file it wrote in a
manifest, :data:`MANIFEST` (``{"generator": ..., "files": [relative paths]}``). When the scene is
complete it replaces, entry by entry, only the top-level entries it writes (``images/``, ``sparse/``,
``gt/``, ...) and deletes the files the *previous* manifest lists that the new scene does not write
again (e.g. the old ``gt/lidar.ply`` when ``tiny-scene`` replaces an aerial scene).

The rule:

* everything the previous manifest does not list is kept (``stars_gs_run/``, ``notes.txt``, ...);
* an entry the generator must write that holds files no manifest lists (e.g. a user's photo in
  ``images/``) is refused with a one-line ``FileExistsError`` before any work, and nothing changes;
* a non-empty folder without a manifest is refused too (it is not a scene folder), except a scene
  written before manifests existed, recognised by its ``gt/meta.json`` or ``gt/scene.json``: then
  ``images/``, ``sparse/`` and ``gt/`` count as the generator's;
* an interruption leaves the previous scene as it was (the new files are moved in only at the end,
  and moved back out if that fails).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path, PurePosixPath
from typing import Iterator, List, Optional, Sequence, Set, Union

MANIFEST = ".stars_gs_scene.json"
# What the generators wrote before they wrote manifests.
LEGACY_ENTRIES = ("images", "sparse", "gt")


def relative_files(root: Path) -> List[str]:
    """Sorted POSIX paths, relative to ``root``, of the files and links under it (links not followed)."""
    root = Path(root)
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        base = Path(dirpath)
        links = [d for d in dirnames if (base / d).is_symlink()]
        out.extend((base / n).relative_to(root).as_posix() for n in filenames + links)
    return sorted(out)


def _safe_relative(rel: str) -> bool:
    """A manifest entry that stays inside the scene folder (no absolute path, no ``..``)."""
    p = PurePosixPath(rel)
    return bool(rel) and not p.is_absolute() and ".." not in p.parts


def _is_legacy_scene(folder: Path) -> bool:
    """A scene written by this project's generators before they wrote a manifest."""
    for name, key in (("meta.json", "generator"), ("scene.json", "box")):
        try:
            doc = json.loads((folder / "gt" / name).read_text())
        except (OSError, ValueError):
            continue
        if isinstance(doc, dict) and key in doc and (key != "generator" or str(doc[key]).startswith("stars_gs_ns")):
            return True
    return False


def owned_files(folder: Union[str, Path]) -> Optional[Set[str]]:
    """The files of ``folder`` an earlier generator wrote (relative POSIX paths); None when ``folder``
    does not exist. ``FileExistsError`` (one line) when it is not a folder, when its manifest is
    unreadable, or when it is neither empty nor a scene folder."""
    out = Path(folder)
    if not out.exists() and not out.is_symlink():
        return None
    if not out.is_dir():
        raise FileExistsError(f"{out} exists and is not a folder; choose another output folder")
    manifest = out / MANIFEST
    if manifest.exists():
        try:
            doc = json.loads(manifest.read_text())
            files = [str(f) for f in doc["files"]]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise FileExistsError(f"{manifest} is not a readable scene manifest ({type(exc).__name__}); "
                                  f"delete the scene files you no longer need and {manifest}, then run again") from exc
        return {f for f in files if _safe_relative(f)} | {MANIFEST}
    if _is_legacy_scene(out):
        return {f"{name}/{rel}" for name in LEGACY_ENTRIES if (out / name).is_dir()
                for rel in relative_files(out / name)}
    if any(out.iterdir()):
        raise FileExistsError(f"{out} is not empty and holds no generated scene ({MANIFEST}); "
                              "choose another output folder (or an empty one)")
    return set()


def check_writable_entries(folder: Path, entries: Sequence[str], owned: Set[str]) -> None:
    """``FileExistsError`` (one line) when one of the top-level ``entries`` the generator writes holds a
    file that ``owned`` (the previous manifest) does not list: replacing it would delete that file."""
    folder = Path(folder)
    for name in entries:
        target = folder / name
        if not target.exists() and not target.is_symlink():
            continue
        if target.is_dir() and not target.is_symlink():
            foreign = [f"{name}/{rel}" for rel in relative_files(target) if f"{name}/{rel}" not in owned]
        else:
            foreign = [] if name in owned else [name]
        if foreign:
            raise FileExistsError(
                f"{target} holds {len(foreign)} file(s) the generator did not write (e.g. {foreign[0]}) and "
                f"would be replaced; move them out of {target} or choose another output folder")


def _prune_empty_parents(path: Path, root: Path) -> None:
    """Remove the now-empty folders from ``path``'s parent up to (not including) ``root``."""
    parent = path.parent
    while parent != root and root in parent.parents:
        try:
            parent.rmdir()
        except OSError:
            return
        parent = parent.parent


def _move_in(tmp: Path, out: Path, owned: Set[str]) -> None:
    """Replace ``out``'s entries by ``tmp``'s (the manifest last), then delete the files ``owned`` lists
    that the new scene no longer has; on failure the moved entries are put back."""
    names = sorted((p.name for p in tmp.iterdir()), key=lambda n: (n == MANIFEST, n))
    old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
    done: List[str] = []
    try:
        for name in names:
            if (out / name).exists() or (out / name).is_symlink():
                os.replace(out / name, old / name)
            os.replace(tmp / name, out / name)
            done.append(name)
    except BaseException:
        for name in reversed(done):
            os.replace(out / name, tmp / name)
        for entry in old.iterdir():
            os.replace(entry, out / entry.name)
        shutil.rmtree(old, ignore_errors=True)
        raise
    shutil.rmtree(old, ignore_errors=True)
    for rel in sorted(owned):
        if PurePosixPath(rel).parts[0] in names:
            continue
        stale = out / rel
        if stale.is_symlink() or stale.is_file():
            stale.unlink()
            _prune_empty_parents(stale, out)


@contextlib.contextmanager
def scene_output_dir(out_dir: Union[str, Path], generator: str, entries: Sequence[str]) -> Iterator[Path]:
    """Yield an empty temporary folder next to ``out_dir`` for a generator to write a scene into; on
    success its contents, plus :data:`MANIFEST`, go into ``out_dir`` by the rule of the module docstring.

    ``entries``: the top-level names the generator writes (checked before the block runs, so a refusal
    costs nothing). On any exception (or KeyboardInterrupt) ``out_dir`` is left as it was.
    """
    out = Path(out_dir)
    owned = owned_files(out)
    if owned is not None:
        check_writable_entries(out, entries, owned)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        yield tmp
        extra = sorted({p.name for p in tmp.iterdir()} - set(entries))
        if extra:
            raise RuntimeError(f"generator {generator} wrote {extra}, outside its declared entries {list(entries)}")
        manifest = {"generator": generator, "files": sorted(relative_files(tmp) + [MANIFEST])}
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
        os.chmod(tmp, 0o755)  # mkdtemp makes it 0700
        if owned is None:
            os.replace(tmp, out)
            return
        owned = owned_files(out) or set()  # the folder may have changed while the scene was generated
        check_writable_entries(out, entries, owned)
        _move_in(tmp, out, owned)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)

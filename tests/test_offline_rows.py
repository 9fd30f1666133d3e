"""benchmarks/offline.py rows: scored cells become result rows with their provenance."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _offline():
    spec = importlib.util.spec_from_file_location("offline", REPO / "benchmarks" / "offline.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _cell(root: Path, method: str, f1=None):
    cell = root / "cells" / "s_0" / method
    cell.mkdir(parents=True)
    (cell / "train.json").write_text(json.dumps({"key": "t", "scene": "s_0", "method": method, "psnr": 30.0}))
    if f1 is not None:
        (cell / "geometry.json").write_text(json.dumps({"key": "g", "f1": f1, "f1_fine": f1 + 0.1}))


def test_rows_carry_provenance_and_refuse_missing_or_unscored_cells(tmp_path, capsys):
    offline = _offline()
    root, out = tmp_path / "hbench", tmp_path / "rows.json"
    _cell(root, "stars-gs", 0.45)
    _cell(root, "2dgs", 0.44)
    _cell(root, "splatfacto")  # trained, not meshed
    assert offline.main(["rows", str(root), "s_0", "stars-gs,2dgs", str(out), "commit=abc", "gpu=NVIDIA H100"]) == 0
    rows = json.loads(out.read_text())
    assert [(r["method"], r["f1"], r["f1_fine"], r["psnr"]) for r in rows] == [
        ("stars-gs", 0.45, 0.55, 30.0), ("2dgs", 0.44, 0.54, 30.0)]
    assert all(r["provenance"] == {"commit": "abc", "gpu": "NVIDIA H100"} for r in rows)
    before = out.read_text()
    assert offline.main(["rows", str(root), "s_0", "stars-gs,nosuch", str(out)]) == 1
    assert "no cell" in capsys.readouterr().err and out.read_text() == before  # nothing overwritten
    assert offline.main(["rows", str(root), "s_0", "splatfacto", str(out)]) == 1
    assert "not scored yet" in capsys.readouterr().err and out.read_text() == before
    assert offline.main(["rows", str(root), "s_0", "stars-gs", str(out), "commit"]) == 2

"""`stars-gs eval floaters`: pixels classed by their median depth's error and attributed to the
Gaussian the mesh takes their depth from; checked against brute force and on a run whose truth is
its own depth (all right) or that depth moved (all far off, on the side it was moved to)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from stars_gs_ns.evaluation.floaters import CLASSES, attribution_table, pixel_classes


def test_pixel_classes_follow_the_signed_error():
    true = torch.tensor([10.0, 10.0, 10.0, 10.0, 10.0, 0.0, 10.0])
    pred = torch.tensor([10.2, 9.75, 10.8, 11.5, 8.0, 10.0, 0.0])
    # within tau 0.3, between (0.8 > tau, <= far 1), behind (1.5 > far), in front (-2), no truth, no depth
    assert pixel_classes(pred, true, tau=0.3, far=1.0).tolist() == [0, 0, 1, 2, 3, -1, -1]


def test_attribution_table_is_the_pixel_weighted_brute_force():
    g = torch.Generator().manual_seed(3)
    n, p = 50, 4000
    ids = torch.randint(-1, n, (p,), generator=g)
    classes = torch.randint(-1, len(CLASSES), (p,), generator=g)
    attrs = {"opacity": torch.rand(n, generator=g), "scale_max_m": torch.rand(n, generator=g) * 5}
    table = attribution_table(ids, classes, attrs)
    ids_np, cls_np = ids.numpy(), classes.numpy()
    scored = (ids_np >= 0) & (cls_np >= 0)
    for c, name in enumerate(CLASSES):
        sel = ids_np[scored & (cls_np == c)]
        row = table[name]
        assert row["pixels"] == len(sel) and row["gaussians"] == len(set(sel.tolist()))
        assert row["share"] == pytest.approx(len(sel) / scored.sum())
        for a, values in attrs.items():
            want = np.quantile(values.numpy().astype(np.float64)[sel], [0.1, 0.5, 0.9])  # one entry per pixel
            assert [row[a]["p10"], row[a]["p50"], row[a]["p90"]] == pytest.approx(want.tolist(), rel=1e-6)
    assert sum(table[c]["pixels"] for c in CLASSES) == scored.sum()


@pytest.fixture(scope="module")
def run_and_truth(tiny_scene, tmp_path_factory):
    """A stars-gs run of the tiny scene (seeded, untrained) and its own median depth as an archive."""
    from test_hostile_inputs_config import make_run

    from stars_gs_ns.export.mesh import export_views

    root = tmp_path_factory.mktemp("floaters")
    config = make_run(tiny_scene, root / "run")
    export_views(config, root / "own", with_rgb=False)
    return config, root


def _shifted(archive, out, shift: float):
    """A copy of `archive` whose depths are `shift` further from the camera."""
    from stars_gs_ns.export.view_archive import read_view_archive, write_view_archive

    views = [(np.where(d > 0, d + shift, 0.0), rgb, K, w2c) for d, rgb, K, w2c in read_view_archive(archive)]
    write_view_archive(views, out, with_rgb=False)
    return out


def test_a_run_against_its_own_depth_is_all_right_and_moved_truth_all_far(run_and_truth, capsys):
    from stars_gs_ns.evaluation.floaters import EvalFloaters, floater_report

    config, root = run_and_truth
    EvalFloaters(load_config=config, truth=root / "own", output_dir=root / "same", tau=0.05, far=0.5).main()
    same = json.loads((root / "same" / "floaters.json").read_text())
    assert same["views"] == 8  # every training camera (10 views, 2 held out) matched by its pose
    assert same["table"]["within_tau"]["share"] == 1.0 and same["table"]["within_tau"]["pixels"] > 500
    got = same["table"]["within_tau"]
    assert {"opacity", "scale_max_m", "flatness", "planarity", "degree"} <= set(got)
    assert 0 < got["opacity"]["p10"] <= got["opacity"]["p90"] <= 1 and got["degree"]["p50"] >= 1
    assert "| within_tau |" in capsys.readouterr().out

    # truth 2 m deeper: the run's depth is in front of it everywhere; 2 m nearer: behind it
    for shift, where in ((2.0, "in_front"), (-2.0, "behind")):
        truth = _shifted(root / "own", root / f"moved{shift}", shift)
        report = floater_report(config, truth, root / f"out{shift}", tau=0.05, far=0.5)
        assert report.table[where]["share"] > 0.99, (shift, report.table)


def test_bad_arguments_are_one_line_before_loading(tmp_path):
    from stars_gs_ns.evaluation.floaters import EvalFloaters

    with pytest.raises(ValueError, match="not a view archive"):
        EvalFloaters(load_config=tmp_path / "c.yml", truth=tmp_path)
    (tmp_path / "views.json").write_text("{}")
    with pytest.raises(ValueError, match="0 < tau < far"):
        EvalFloaters(load_config=tmp_path / "c.yml", truth=tmp_path, tau=2.0, far=1.0)

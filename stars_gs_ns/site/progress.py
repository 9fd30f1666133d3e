"""Live table of region trainings (state, step, PSNR, ETA), fed by each job's progress.json."""

from __future__ import annotations

import json
from typing import List

from rich.live import Live
from rich.table import Table

from stars_gs_ns.training.region_job import RegionJob
from nerfstudio.utils.rich_utils import CONSOLE


def _fmt_eta(seconds) -> str:
    if seconds is None:
        return "-"
    m, s = divmod(int(seconds), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def job_state(job: RegionJob) -> dict:
    """{"state", "step", "total", "psnr", "eta_s", "gaussians"} of a job from its files."""
    done = job.result()
    if done is not None:
        return {"state": "done", "step": job.iterations, "total": job.iterations, "psnr": round(done["psnr"], 2),
                "eta_s": 0, "gaussians": done["gaussians"]}
    try:
        prog = json.loads(job.progress_path.read_text())
    except (OSError, ValueError):
        return {"state": "waiting", "step": 0, "total": job.iterations, "psnr": None, "eta_s": None, "gaussians": None}
    return {"state": "training", **prog}


def region_table(jobs: List[RegionJob]) -> Table:
    table = Table(title="regions", expand=False)
    for col, just in (("region", "right"), ("state", "left"), ("step", "right"), ("PSNR", "right"),
                      ("ETA", "right"), ("#G", "right")):
        table.add_column(col, justify=just)
    for job in jobs:
        s = job_state(job)
        style = {"done": "green", "training": "yellow"}.get(s["state"], "dim")
        table.add_row(str(job.region_id), f"[{style}]{s['state']}[/{style}]", f"{s['step']}/{s['total']}",
                      "-" if s.get("psnr") is None else f"{s['psnr']:.2f}", _fmt_eta(s.get("eta_s")),
                      "-" if s.get("gaussians") is None else f"{s['gaussians']:,}")
    return table


class RegionTable:
    """Context manager: a rich Live table refreshed on each executor poll (no-op when disabled)."""

    def __init__(self, jobs: List[RegionJob], enabled: bool = True):
        self.jobs, self.enabled, self.live = jobs, enabled, None

    def __enter__(self):
        if self.enabled:
            self.live = Live(region_table(self.jobs), console=CONSOLE, auto_refresh=False, transient=False)
            self.live.__enter__()
        return self

    def refresh(self) -> None:
        if self.live is not None:
            self.live.update(region_table(self.jobs), refresh=True)

    def __exit__(self, *exc):
        if self.live is not None:
            self.live.__exit__(*exc)
        return False

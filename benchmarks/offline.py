"""Helpers for benchmark runs on the GPU machine, which has no network."""

from stars_gs_ns.evaluation.lpips import offline_lpips_for_splatfacto


def splatfacto_offline() -> None:
    """splatfacto downloads AlexNet for LPIPS when it is built; stand it in offline."""
    offline_lpips_for_splatfacto()

"""Every old option name the package still accepts, in one place.

Two generations of names:

- the model's flat neighbourhood options (`nbr_k`, ..., and `neighbourhood` given a mode string),
  from before the neighbourhood had its own config: accepted as flags (tyro aliases), as dotted
  options (`training.launch.with_option`) and in saved config.yml files (the model config's
  `__setstate__`), all landing on the fields of `NeighbourhoodConfig`;
- six speed switches folded into the model's one `accel` option: refused with a message naming it
  (a config.yml that holds them loads with them dropped).

Nothing here imports the configs it maps onto, so the configs can import it.
"""

from __future__ import annotations

from typing import Dict, Optional

import tyro

LEGACY_OPTIONS: Dict[str, str] = {
    "nbr_k": "k", "nbr_r_max": "r_max", "nbr_radius_from": "radius_from", "nbr_loss_reduction": "loss_reduction",
    "nbr_keep_fraction": "keep_fraction", "nbr_lambda_max": "lambda_max", "nbr_start_step": "start",
    "nbr_ramp_steps": "ramp", "nbr_modulation": "modulation", "nbr_rebuild_every": "rebuild_every",
}
"""The model's flat options before the neighbourhood had its own config: old name -> field of
NeighbourhoodConfig (`--pipeline.model.nbr-k` is `--pipeline.model.neighbourhood.k`)."""
_FLAT_NAME = {new: old for old, new in LEGACY_OPTIONS.items()} | {"mode": "neighbourhood"}

REMOVED_SPEED_OPTIONS = ("nbr_backend", "nbr_compile", "nbr_overlap", "nbr_triton", "nbr_cuda_graphs",
                         "nbr_spatial_order")
"""Speed switches folded into the model's one `accel` option (spatial order removed: no measured gain)."""
REMOVED_SPEED_MESSAGE = ("the speed switches --pipeline.model.nbr-backend/compile/overlap/triton/cuda-graphs/"
                         "spatial-order were removed: use --pipeline.model.accel auto (the fastest measured CUDA "
                         "path) or eager (plain torch)")


def flat_alias(field_name: str):
    """A NeighbourhoodConfig field's flag under its flat name, as a tyro alias."""
    return tyro.conf.arg(aliases=("--pipeline.model." + _FLAT_NAME[field_name].replace("_", "-"),))


def removed_speed_aliases():
    """The removed speed switches' flags, as tyro aliases of the field that refuses them."""
    return tyro.conf.arg(aliases=tuple("--pipeline.model." + name.replace("_", "-") for name in REMOVED_SPEED_OPTIONS))


def legacy_option(name: str) -> Optional[str]:
    """The new dotted name (under the model) of an old flat model option, None if `name` is not one;
    raises for a removed speed switch, naming its replacement."""
    if name in REMOVED_SPEED_OPTIONS:
        raise ValueError(f"{name}: {REMOVED_SPEED_MESSAGE}")
    if name == "neighbourhood":
        return "neighbourhood.mode"
    return f"neighbourhood.{LEGACY_OPTIONS[name]}" if name in LEGACY_OPTIONS else None


def upgrade_flat_options(state: Dict, neighbourhood_config: type) -> Dict:
    """A model config's fields as a config.yml with the flat names stored them (flat nbr_* entries,
    `neighbourhood` a mode string) -> the current fields: those entries in a `neighbourhood_config`
    (the NeighbourhoodConfig class), the removed speed switches dropped. Current fields pass unchanged."""
    state = dict(state)
    nbr = state.get("neighbourhood")
    if not isinstance(nbr, neighbourhood_config):
        nbr = neighbourhood_config(**({"mode": nbr} if isinstance(nbr, str) else {}))
    for old in list(state):
        if old in REMOVED_SPEED_OPTIONS:
            del state[old]
        elif old in LEGACY_OPTIONS:
            setattr(nbr, LEGACY_OPTIONS[old], state.pop(old))
    state["neighbourhood"] = nbr
    state.setdefault("accel", "auto")
    state.setdefault("removed_speed_switch", None)
    return state

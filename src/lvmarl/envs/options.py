"""Checks of the options every task factory takes (``action_space``, ``episode_length``,
``obs_mode``, ``obsk``) that several environment modules share."""

from __future__ import annotations


def check_no_obs_options(name: str, obs_mode: str = "default", obsk: int = 1) -> None:
    """For tasks with one observation layout: refuse ``obs_mode``/``obsk`` (one-line error)."""
    if obs_mode != "default":
        raise ValueError(
            f"env {name!r} has one observation layout; obs_mode={obs_mode!r} is not available "
            "(valid: default)"
        )
    if obsk != 1:
        raise ValueError(f"env {name!r} has no obsk option (got obsk={obsk})")

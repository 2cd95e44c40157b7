"""The MPE tasks of the paper, through jaxmarl (docs/algorithms.md, "MPE conventions"): 25-step
episodes ended by truncation, the team reward is the sum of all agents' rewards, the critic sees
every agent's observation."""

from __future__ import annotations

from jaxmarl.environments.mpe.default_params import CONTINUOUS_ACT, DISCRETE_ACT
from jaxmarl.environments.mpe.simple_reference import SimpleReferenceMPE
from jaxmarl.environments.mpe.simple_speaker_listener import SimpleSpeakerListenerMPE
from jaxmarl.environments.mpe.simple_spread import SimpleSpreadMPE

from lvmarl.envs.jaxmarl_adapter import JaxMarlTask

MPE_EPISODE_LENGTH = 25

_SCENARIOS = {
    "simple_spread": SimpleSpreadMPE,
    "simple_reference": SimpleReferenceMPE,
    "simple_speaker_listener": SimpleSpeakerListenerMPE,
}


def make_mpe(
    scenario: str,
    action_space: str = "default",
    episode_length: int | None = None,
    obs_mode: str = "default",
    obsk: int = 1,
):
    """An MPE scenario as a ``Task``; ``action_space`` is "continuous" (the default) or
    "discrete"."""
    from lvmarl.envs.registry import check_no_obs_options

    check_no_obs_options(f"mpe/{scenario}", obs_mode, obsk)
    if action_space == "default":
        action_space = "continuous"
    length = episode_length or MPE_EPISODE_LENGTH
    env = _SCENARIOS[scenario](
        action_type=CONTINUOUS_ACT if action_space == "continuous" else DISCRETE_ACT,
        # The adapter owns the time limit; the env's own limit must never come first.
        max_steps=length + 1,
    )
    return JaxMarlTask(f"mpe/{scenario}", env, length, discrete=action_space == "discrete")


SCENARIOS = tuple(_SCENARIOS)

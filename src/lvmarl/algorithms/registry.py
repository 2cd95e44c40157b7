"""The algorithms as combinations of orthogonal choices (docs/algorithms.md).

clip_happo differs from happo in exactly one field: ``weight="clipped"`` instead of ``"raw"``.
Which update scheme runs a row is decided in ``lvmarl.algorithms.schemes.scheme_for``; a row no
scheme implements is refused there, when the configuration is built.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

UpdateScheme = Literal["sequential", "simultaneous"]
TrustRegion = Literal["ppo", "trpo"]
WeightKind = Literal["none", "raw", "clipped", "others_clipped"]
CriticKind = Literal["centralized", "local"]


@dataclass(frozen=True)
class AlgorithmSpec:
    """update: agents updated one after another (with the factor) or all at once.
    trust_region: PPO's clipped surrogate with Adam, or a TRPO step (KL-constrained).
    weight: what multiplies agent m's ratio. For a sequential update, given the ratio product M
        of the agents updated before it: 1, M, or min(M, c) (``weights.previous_agents_weight``).
        ``others_clipped`` is CoPPO's: the product of *every other* agent's current ratio,
        clipped to [1 − ε₂, 1 + ε₂], and the agent's whole term clipped again with ε₁
        (``weights.other_agents_weight``, ``coppo.coppo_loss``).
    critic: one V on the global state, or one V per agent on its own observation.
    share_actor: one actor parameter set for all agents (the default of the ``share_actor`` key).
    """

    update: UpdateScheme
    trust_region: TrustRegion
    weight: WeightKind
    critic: CriticKind
    share_actor: bool


ALGORITHMS: dict[str, AlgorithmSpec] = {
    "happo": AlgorithmSpec("sequential", "ppo", "raw", "centralized", False),
    "clip_happo": AlgorithmSpec("sequential", "ppo", "clipped", "centralized", False),
    "hatrpo": AlgorithmSpec("sequential", "trpo", "raw", "centralized", False),
    "clip_hatrpo": AlgorithmSpec("sequential", "trpo", "clipped", "centralized", False),
    "mappo": AlgorithmSpec("simultaneous", "ppo", "none", "centralized", True),
    "ippo": AlgorithmSpec("simultaneous", "ppo", "none", "local", False),
    "coppo": AlgorithmSpec("simultaneous", "ppo", "others_clipped", "centralized", True),
}

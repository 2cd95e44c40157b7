"""Update rules. An algorithm is a handful of orthogonal choices (``registry.AlgorithmSpec``):
update scheme, trust region, the weight on the previous agents' ratio product, critic, sharing."""

from lvmarl.algorithms.registry import ALGORITHMS, AlgorithmSpec

__all__ = ["ALGORITHMS", "AlgorithmSpec"]

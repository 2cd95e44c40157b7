"""Policy and value networks, and the action distributions they parameterize."""

from lvmarl.networks.distributions import Categorical, Gaussian
from lvmarl.networks.mlp import MLP, Actor, Critic

__all__ = ["MLP", "Actor", "Critic", "Gaussian", "Categorical"]

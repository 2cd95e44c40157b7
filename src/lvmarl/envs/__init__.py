"""Environments: the ``Task`` interface, adapters, and the registry of named tasks."""

from lvmarl.envs.base import Observation, StepResult, Task
from lvmarl.envs.registry import available, make, register

__all__ = ["Observation", "StepResult", "Task", "available", "make", "register"]

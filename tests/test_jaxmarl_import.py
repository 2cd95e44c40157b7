"""lvmarl imports only the jaxmarl environment modules it uses; jaxmarl itself stays whole; and
importing lvmarl runs no JAX operation."""

import subprocess
import sys

SCRIPT = """
import sys
from lvmarl.envs import make
make("mpe/simple_spread")
print("jaxmarl.environments.storm" in sys.modules, "matplotlib" in sys.modules,
      "lvmarl.envs.smax" in sys.modules)
import jaxmarl
env = jaxmarl.make("MPE_simple_spread_v3")
from jaxmarl.environments.mpe import SimpleSpreadMPE
from jaxmarl.environments.mpe.simple_spread import SimpleSpreadMPE as Direct
print(type(env).__name__, SimpleSpreadMPE is Direct, "jaxmarl.environments.storm" in sys.modules)
"""


def test_jaxmarl_package_runs_only_when_used():
    result = subprocess.run(
        [sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    # making an MPE task loads neither jaxmarl's other environments, nor matplotlib, nor the
    # SMAX maps; the first use of jaxmarl's own names runs its package, silently, and the
    # classes are the same ones
    assert result.stdout.splitlines() == ["False False False", "SimpleSpreadMPE True True"]


REGISTRY_SCRIPT = """
import sys
from lvmarl.envs import registry
print(registry.is_known("mpe/simple_spread"), "lvmarl.envs.smax" in sys.modules)
try:
    registry.register("smax/3m", lambda **options: None)
except ValueError as error:
    print("refused" if "already registered" in str(error) else error)
registry.register("mine/task", lambda **options: None)
print(registry.is_builtin("smax/3m"), registry.is_builtin("majority/4"),
      registry.is_builtin("mine/task"), registry.is_known("smax/MMM2"))
"""


def test_smax_maps_are_registered_when_looked_up():
    result = subprocess.run(
        [sys.executable, "-c", REGISTRY_SCRIPT], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    # an MPE name needs no SMAX import; a user's smax/ name that is a built-in map is refused
    # at once; the built-in tasks are told apart from the user's
    assert result.stdout.splitlines() == ["True False", "refused", "True True False True"]


COMPILE_SCRIPT = """
import jax.monitoring
compiled = []
jax.monitoring.register_event_duration_secs_listener(
    lambda event, seconds, **kwargs: compiled.append(event)
    if event == "/jax/core/compile/backend_compile_duration" else None
)
import lvmarl.algorithms, lvmarl.cli, lvmarl.envs, lvmarl.networks, lvmarl.training.loop
print(len(compiled))
import jax.numpy as jnp
jnp.log(2.0 * jnp.pi).block_until_ready()
print(len(compiled))
"""


def test_importing_lvmarl_compiles_nothing():
    result = subprocess.run(
        [sys.executable, "-c", COMPILE_SCRIPT], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    # an operation at import time would compile a program in every process (tens of ms each
    # on two cores); the listener does see the first operation after the imports
    assert result.stdout.splitlines() == ["0", "1"]

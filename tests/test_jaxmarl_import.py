"""lvmarl imports only the jaxmarl environment modules it uses; jaxmarl itself stays whole."""

import subprocess
import sys

SCRIPT = """
import sys
from lvmarl.envs import make
make("mpe/simple_spread")
print("jaxmarl.environments.storm" in sys.modules, "matplotlib" in sys.modules)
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
    # making an MPE task loads neither jaxmarl's other environments nor matplotlib; the first
    # use of jaxmarl's own names runs its package, silently, and the classes are the same ones
    assert result.stdout.splitlines() == ["False False", "SimpleSpreadMPE True True"]

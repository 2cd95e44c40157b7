"""lvmarl against JaxMARL's own IPPO at that script's settings, written as JSON.

The peer is ``baselines/IPPO/ippo_ff_mpe.py`` of a JaxMARL checkout at its
``config/ippo_ff_mpe.yaml`` (MPE_simple_spread_v3 with discrete actions, 16 envs x 128 steps,
64x64 tanh, 4 epochs x 4 minibatches, one seed, learning rate annealed). lvmarl runs at the
nearest settings (``LVMARL_KEYS``) as ``lvmarl train`` does, one fresh process per run, with no
program store, so every run pays its first compile as a new configuration in a sweep does.

The peer's code is not part of this repository: ``--peer-script`` points at a checkout, and the
script is imported from there (its ``make_train``), compiled ahead of time (the compile is timed
apart) and run once, in a fresh process each time. Its module imports ``distrax``, ``hydra``,
``omegaconf`` and ``wandb`` (kept disabled here); the interpreter given by ``--peer-python`` must
have them and jaxmarl:

    git clone https://github.com/FLAIROx/JaxMARL /tmp/JaxMARL
    python -m venv /tmp/peer && /tmp/peer/bin/pip install jax jaxmarl distrax hydra-core wandb
    python benchmarks/peer.py --peer-script /tmp/JaxMARL/baselines/IPPO/ippo_ff_mpe.py \\
        --peer-python /tmp/peer/bin/python --out benchmarks/results/peer.json

The runs alternate (peer, then each lvmarl variant, ``--repeats`` rounds), so that a machine
whose speed drifts slows every side alike. Each run reports env steps per second of training
(compile excluded) and its first compile; the JSON also has, per variant, the median rate
relative to the peer's median. Without ``--peer-script`` only lvmarl's runs are made.

    python benchmarks/peer.py [--variants mappo,ippo,ippo-shared] [--steps 600000]
        [--repeats 3] [--peer-script PATH --peer-python PYTHON] [--baseline-src SRC]
        [--out FILE]

``--baseline-src`` runs an older lvmarl (for example a ``git worktree`` of an earlier commit,
its ``src`` folder) after each variant, in the same turns: the before and after of a change
measured side by side.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from provenance import header, publish  # noqa: E402

# the peer's ippo_ff_mpe.yaml in lvmarl's keys; lvmarl's own defaults for the rest (LayerNorm on
# the inputs, value normalization, its learning rates and clips)
LVMARL_KEYS = {
    "env": "mpe/simple_spread",
    "action_space": "discrete",
    "n_envs": 16,
    "rollout_len": 128,
    "hidden": "64,64",
    "ppo_epochs": 4,
    "num_minibatches": 4,
    "critic_epochs": 4,
    "critic_minibatches": 4,
    "seeds": 1,
    "eval_interval": 0,
    "compile_cache": "off",
}
VARIANTS = {
    "mappo": {"algo": "mappo"},
    "ippo": {"algo": "ippo"},
    "ippo-shared": {"algo": "ippo", "share_actor": "true"},
    "happo": {"algo": "happo"},
    "clip_happo": {"algo": "clip_happo"},
}
PEER_OVERRIDES = {"NUM_SEEDS": 1, "WANDB_MODE": "disabled"}


def run_lvmarl(variant: str, steps: int, source: Path | None = None) -> dict:
    """``lvmarl train`` of ``variant`` for ``steps`` env steps in a fresh process: the
    training loop's rate (compile and the final evaluation excluded) and its compile time.
    source: another lvmarl source folder (a checkout's ``src``) to run instead of the
    installed one; its runs are labelled ``variant@baseline``."""
    keys = {**LVMARL_KEYS, **VARIANTS[variant], "total_steps": steps, "progress": "false"}
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder) / "run"
        arguments = [f"{k}={v}" for k, v in keys.items()] + [f"out={out}"]
        command = [sys.executable, "-m", "lvmarl.cli", "train", *arguments]
        start = time.perf_counter()
        env = None if source is None else {**os.environ, "PYTHONPATH": str(source)}
        done = subprocess.run(command, capture_output=True, text=True, check=False, env=env)
        process_seconds = time.perf_counter() - start
        if source is not None:
            variant = f"{variant}@baseline"
        if done.returncode:
            return {"side": "lvmarl", "variant": variant, "error": done.stderr[-800:]}
        summary = json.loads((out / "summary.json").read_text())
    done_steps = summary["env_steps"] if "env_steps" in summary else steps
    return {
        "side": "lvmarl",
        "variant": variant,
        "env_steps": done_steps,
        "env_steps_per_second": round(done_steps / summary["wall_seconds"], 1),
        "compile_seconds": summary["compile_seconds"],
        "process_seconds": round(process_seconds, 2),
    }


def peer_config(script: Path, steps: int, epochs: int | None = None) -> dict:
    """The peer's own yaml next to its script, with ``steps`` total steps and one seed
    (and ``epochs`` update epochs, when given)."""
    import yaml

    config = yaml.safe_load((script.parent / "config" / "ippo_ff_mpe.yaml").read_text())
    config = {**config, **PEER_OVERRIDES, "TOTAL_TIMESTEPS": steps}
    if epochs is not None:
        config["UPDATE_EPOCHS"] = epochs
    return config


def peer_once(script: Path, steps: int, epochs: int | None = None) -> dict:
    """In this process: import the peer's script, compile its training program for one seed
    ahead of time, then run it once. ``epochs``: the number of update epochs instead of the
    yaml's (its phases cannot be compiled apart: with 1 epoch and with 4, the difference is 3
    epochs' time, and the rest is the rollouts and GAE)."""
    import importlib.util

    import jax

    spec = importlib.util.spec_from_file_location("peer_ippo", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.wandb.init(mode="disabled")  # the script logs every update through wandb.log
    config = peer_config(script, steps, epochs)
    key = jax.random.PRNGKey(config["SEED"])
    start = time.perf_counter()
    compiled = jax.jit(module.make_train(config)).lower(key).compile()
    compile_seconds = time.perf_counter() - start
    start = time.perf_counter()
    jax.block_until_ready(compiled(key))
    seconds = time.perf_counter() - start
    updates = config["TOTAL_TIMESTEPS"] // config["NUM_STEPS"] // config["NUM_ENVS"]
    done_steps = updates * config["NUM_STEPS"] * config["NUM_ENVS"]
    return {
        "side": "peer",
        "variant": "jaxmarl-ippo" if epochs is None else f"jaxmarl-ippo-{epochs}-epochs",
        "env_steps": done_steps,
        "env_steps_per_second": round(done_steps / seconds, 1),
        "compile_seconds": round(compile_seconds, 3),
    }


def run_peer(python: str, script: Path, steps: int, epochs: int | None = None) -> dict:
    """``peer_once`` in a fresh process of ``python``."""
    command = [python, __file__, "--one-peer", str(script), "--steps", str(steps)]
    if epochs is not None:
        command += ["--peer-epochs", str(epochs)]
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    process_seconds = time.perf_counter() - start
    lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
    if done.returncode or not lines:
        return {"side": "peer", "variant": "jaxmarl-ippo", "error": done.stderr[-800:]}
    return {**json.loads(lines[-1]), "process_seconds": round(process_seconds, 2)}


def summarize(runs: list[dict]) -> dict:
    """Per variant: the median rate and compile, and the ratios to the peer's medians."""
    by_variant: dict[str, list[dict]] = {}
    for run in runs:
        if "error" not in run:
            by_variant.setdefault(run["variant"], []).append(run)
    medians = {
        variant: {
            "runs": len(rows),
            "env_steps_per_second": statistics.median(r["env_steps_per_second"] for r in rows),
            "compile_seconds": statistics.median(r["compile_seconds"] for r in rows),
        }
        for variant, rows in by_variant.items()
    }
    peer = medians.get("jaxmarl-ippo")
    if peer is not None:
        for row in medians.values():
            row["rate_vs_peer"] = round(
                row["env_steps_per_second"] / peer["env_steps_per_second"], 3
            )
            row["compile_vs_peer"] = round(row["compile_seconds"] / peer["compile_seconds"], 3)
    return medians


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", default="mappo,ippo,ippo-shared")
    parser.add_argument("--steps", type=int, default=600_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--peer-script", type=Path, help="JaxMARL's baselines/IPPO/ippo_ff_mpe.py")
    parser.add_argument("--peer-python", default=sys.executable)
    parser.add_argument("--out", type=Path, help="write the JSON here as well")
    parser.add_argument(
        "--peer-phases",
        action="store_true",
        help="also run the peer with 1 update epoch (to split its rollouts from its update)",
    )
    parser.add_argument(
        "--baseline-src",
        type=Path,
        help="an older lvmarl's src folder, run in the same turns (variant@baseline)",
    )
    parser.add_argument("--one-peer", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--peer-epochs", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one_peer:
        print(json.dumps(peer_once(args.one_peer, args.steps, args.peer_epochs)))
        return
    variants = args.variants.split(",")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        parser.error(f"unknown variant {unknown[0]!r}; choose from {', '.join(VARIANTS)}")
    runs = []
    for repeat in range(args.repeats):
        if args.peer_script:
            for epochs in (None, 1) if args.peer_phases else (None,):
                script = args.peer_script.resolve()
                runs.append(run_peer(args.peer_python, script, args.steps, epochs))
                print(json.dumps({"repeat": repeat, **runs[-1]}), file=sys.stderr)
        for variant in variants:
            for source in (None, args.baseline_src) if args.baseline_src else (None,):
                runs.append(run_lvmarl(variant, args.steps, source))
                print(json.dumps({"repeat": repeat, **runs[-1]}), file=sys.stderr)
    result = {
        **header("peer"),
        "lvmarl_keys": LVMARL_KEYS,
        "variants": {v: VARIANTS[v] for v in variants},
        "steps": args.steps,
        "peer_epochs": peer_config(args.peer_script, args.steps)["UPDATE_EPOCHS"]
        if args.peer_script
        else None,
        "runs": runs,
        "medians": summarize(runs),
    }
    publish(result, args.out)


if __name__ == "__main__":
    main()

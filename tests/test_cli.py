"""``lvmarl`` on the command line: every bad key or value is exit code 2 with a one-line error on
stderr that names it and what is valid, and nothing is written. No case here compiles anything:
each error is found before training starts."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from lvmarl import cli
from lvmarl.algorithms import ALGORITHMS
from lvmarl.envs.registry import available

# A valid small run; each case below breaks one thing.
SMALL = ["n_envs=4", "rollout_len=25", "total_steps=100", "hidden=16,16", "progress=false"]


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    """Run from an empty folder, so that a default out folder (runs/...) would show up too."""
    monkeypatch.chdir(tmp_path)
    return tmp_path


def run_main(args: list[str], capsys) -> tuple[int, str, str]:
    code = cli.main(args)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def assert_one_line_error(err: str, *fragments: str) -> None:
    assert err.endswith("\n") and err.count("\n") == 1, repr(err)
    assert err.startswith("lvmarl: error: "), repr(err)
    for fragment in fragments:
        assert fragment in err, f"{fragment!r} not in {err!r}"


def assert_nothing_written(workdir: Path, out: Path, before: set[str]) -> None:
    assert not out.exists()
    assert {p.name for p in workdir.iterdir()} == before


ALL_ALGOS = ", ".join(ALGORITHMS)
ALL_ENVS = ", ".join(available())

# (arguments, fragments the error must contain: the key or value, and what is valid)
BAD_ARGUMENTS = {
    "unknown key": (["bogus=1"], ["'bogus'", "valid keys:", "algo", "total_steps"]),
    "unknown algorithm": (["algo=nope"], ["algo", "'nope'", f"valid choices: {ALL_ALGOS}"]),
    "unknown env": (["env=mpe/nope"], ["env", "'mpe/nope'", f"valid choices: {ALL_ENVS}"]),
    "bad env parameter": (["env=majority/3"], ["'majority/3'", "even"]),
    "unknown action space": (
        ["action_space=bogus"],
        ["action_space", "'bogus'", "default, continuous, discrete"],
    ),
    "unknown truncation": (["truncation=later"], ["truncation", "'later'", "bootstrap, zero"]),
    "negative total_steps": (["total_steps=-5"], ["total_steps", ">= 1", "-5"]),
    "total_steps below one batch": (["total_steps=99"], ["total_steps", "100", "99"]),
    "zero clip": (["clip=0"], ["clip", "> 0", "0.0"]),
    "negative clip": (["clip=-0.1"], ["clip", "> 0", "-0.1"]),
    "clip not a number": (["clip=big"], ["clip", "number", "'big'"]),
    "zero seeds": (["seeds=0"], ["seeds", ">= 1", "0"]),
    "non-integer n_envs": (["n_envs=2.5"], ["n_envs", "integer", "'2.5'"]),
    "non-numeric n_envs": (["n_envs=four"], ["n_envs", "integer", "'four'"]),
    "bad bool": (["feature_norm=maybe"], ["feature_norm", "true or false", "'maybe'"]),
    "minibatches not dividing the batch": (
        ["num_minibatches=3"],
        ["num_minibatches", "divide", "100", "3"],
    ),
    "critic minibatches not dividing": (
        ["critic_minibatches=7"],
        ["critic_minibatches", "divide", "100", "7"],
    ),
    "gamma above one": (["gamma=1.5"], ["gamma", "<= 1", "1.5"]),
    "empty hidden": (["hidden="], ["hidden", "non-empty"]),
    "zero width": (["hidden=16,0"], ["hidden", ">= 1", "0"]),
    "weight_clip without a clipped weight": (
        ["algo=happo", "weight_clip=2"],
        ["weight_clip", "min(M, c)", "happo", "raw"],
    ),
    "zero weight_clip": (["weight_clip=0"], ["weight_clip", "> 0", "0.0"]),
    "negative threshold in a list by position": (
        ["weight_clip=1,-1"],
        ["weight_clip", "> 0", "-1"],
    ),
    "coppo_clip_others without coppo": (
        ["algo=mappo", "coppo_clip_others=0.2"],
        ["coppo_clip_others", "coppo", "mappo"],
    ),
    "fixed_order without a sequential update": (
        ["algo=mappo", "fixed_order=true"],
        ["fixed_order", "sequential", "mappo"],
    ),
    "bad share_actor": (["share_actor=sometimes"], ["share_actor", "true or false"]),
    "not key=value": (["algo"], ["key=value", "'algo'"]),
    "key given twice": (["seed=1", "seed=2"], ["'seed'", "twice"]),
}


@pytest.mark.parametrize("case", list(BAD_ARGUMENTS))
def test_bad_argument_exit_2_one_line_nothing_written(case, workdir, capsys):
    args, fragments = BAD_ARGUMENTS[case]
    out = workdir / "out"
    before = {p.name for p in workdir.iterdir()}
    # the case's argument comes last, so that it overrides the valid small run
    overridden = {a.partition("=")[0] for a in args}
    base = [a for a in SMALL if a.partition("=")[0] not in overridden]
    code, stdout, err = run_main(["train", *base, f"out={out}", *args], capsys)
    assert code == 2
    assert_one_line_error(err, *fragments)
    assert "Traceback" not in stdout + err
    assert_nothing_written(workdir, out, before)


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


# (file text or None for no file, fragments; "{path}" stands for the file's path)
CONFIG_FILES = {
    "missing": (None, ["{path}", "does not exist"]),
    "invalid yaml": ("algo: [happo,\n", ["{path}", "not valid YAML"]),
    "not a mapping": ("- 1\n- 2\n", ["{path}", "mapping"]),
    "unknown key": ("algo: happo\nbogus: 1\n", ["'bogus'", "valid keys:"]),
    "unknown algorithm": ("algo: nope\n", ["'nope'", f"valid choices: {ALL_ALGOS}"]),
    "bad value": ("clip: -1\n", ["clip", "> 0", "-1"]),
    "non-integer": ("n_envs: 2.5\n", ["n_envs", "integer", "2.5"]),
    "bad bool": ("feature_norm: maybe\n", ["feature_norm", "true or false", "'maybe'"]),
}


@pytest.mark.parametrize("case", list(CONFIG_FILES))
def test_bad_config_file(case, workdir, capsys):
    text, fragments = CONFIG_FILES[case]
    path = workdir / "config.yaml"
    if text is not None:
        write(path, text)
    out = workdir / "out"
    before = {p.name for p in workdir.iterdir()}
    code, _, err = run_main(["train", f"config={path}", f"out={out}"], capsys)
    assert code == 2
    assert_one_line_error(err, *(f.replace("{path}", str(path)) for f in fragments))
    assert_nothing_written(workdir, out, before)


def test_non_empty_out_folder_is_refused(workdir, capsys):
    out = workdir / "taken"
    out.mkdir()
    (out / "metrics.csv").write_text("keep me\n")
    code, _, err = run_main(["train", *SMALL, f"out={out}"], capsys)
    assert code == 2
    assert_one_line_error(err, str(out), "not empty", "out=")
    assert [p.name for p in out.iterdir()] == ["metrics.csv"]
    assert (out / "metrics.csv").read_text() == "keep me\n"
    assert {p.name for p in workdir.iterdir()} == {"taken"}


def test_out_that_is_a_file_is_refused(workdir, capsys):
    out = write(workdir / "a_file", "data\n")
    code, _, err = run_main(["train", *SMALL, f"out={out}"], capsys)
    assert code == 2
    assert_one_line_error(err, str(out), "out=")
    assert out.read_text() == "data\n"


def test_yaml_bool_for_integer_key_is_refused(workdir):
    """Checked at the config layer: with the bug, the command line would start training."""
    from lvmarl.config.engine import ConfigError, build, load_yaml
    from lvmarl.config.train import TrainConfig

    path = write(workdir / "config.yaml", "n_envs: true\n")
    with pytest.raises(ConfigError, match="n_envs"):
        build(TrainConfig, load_yaml(path))


def test_unknown_command_and_theory_command(capsys):
    code, _, err = run_main(["frobnicate"], capsys)
    assert code == 2
    # the valid choices are every command of the table, in its order
    assert_one_line_error(err, "'frobnicate'", "valid choices: " + ", ".join(cli.COMMANDS))
    assert {"train", "eval", "theory", "list", "help", "results", "tune"} <= set(cli.COMMANDS)
    code, _, err = run_main(["theory", "nope"], capsys)
    assert code == 2
    assert_one_line_error(err, "'nope'", "prop1, converge")
    code, _, err = run_main(["help", "nope"], capsys)
    assert code == 2
    assert_one_line_error(err, "'nope'", "train")


def test_list_names_algorithms_and_environments(capsys):
    code, out, err = run_main(["list"], capsys)
    assert code == 0 and err == ""
    lines = out.splitlines()
    for name, spec in ALGORITHMS.items():
        (line,) = [x for x in lines if x.split()[:1] == [name]]
        assert f"update={spec.update}" in line and f"weight={spec.weight}" in line
    for env in available():
        assert f"  {env}" in lines


def test_help_train_lists_every_key_with_default(capsys):
    from lvmarl.config.train import TrainConfig

    code, out, err = run_main(["help", "train"], capsys)
    assert code == 0 and err == ""
    keys = [line.split()[0] for line in out.splitlines() if line.strip()]
    expected = list(TrainConfig.__dataclass_fields__) + ["config", "resume", "checkpoint"]
    assert keys == expected
    (line,) = [x for x in out.splitlines() if x.split()[:1] == ["clip"]]
    assert "0.2" in line


def test_usage(capsys):
    code, out, _ = run_main(["--help"], capsys)
    assert code == 0 and "usage: lvmarl" in out
    code, out, _ = run_main(["help"], capsys)
    assert code == 0 and "usage: lvmarl" in out
    code, out, _ = run_main([], capsys)
    assert code == 2 and "usage: lvmarl" in out


def run_cli(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """``lvmarl`` in a fresh interpreter, where jaxmarl is imported for the first time (it
    prints "Importing submoduled environments..." on stdout unless silenced)."""
    return subprocess.run(
        [sys.executable, "-m", "lvmarl.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=120,
    )


def test_console_script_error_prints_nothing_on_stdout(tmp_path):
    """Unknown env (imports the env registry, and so jaxmarl): exit 2, exactly one line on
    stderr, nothing on stdout."""
    out = tmp_path / "out"
    result = run_cli(["train", "env=mpe/nope", f"out={out}"], tmp_path)
    assert result.returncode == 2, result.stderr
    assert_one_line_error(result.stderr, "'mpe/nope'", f"valid choices: {ALL_ENVS}")
    assert result.stdout == ""
    assert not out.exists() and not (tmp_path / "runs").exists()


def test_bad_key_is_refused_before_jax_is_imported(tmp_path):
    """A typo costs a fraction of a second, not JAX's import."""
    script = (
        "import sys\n"
        "from lvmarl.cli import main\n"
        "code = main(['train', 'lrr=0.1'])\n"
        "print(code, 'jax' in sys.modules)\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, cwd=tmp_path, timeout=60
    )
    assert result.stdout.split() == ["2", "False"], result.stderr
    assert_one_line_error(result.stderr, "'lrr'", "valid keys:")


@pytest.mark.slow  # a fresh interpreter importing every task family
def test_console_script_list_prints_only_its_own_lines(tmp_path):
    result = run_cli(["list"], tmp_path)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("algorithms:\n"), result.stdout[:200]
    assert "ubmoduled" not in result.stdout + result.stderr
    assert result.stderr == ""

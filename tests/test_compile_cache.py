"""compile_cache=: the persistent compilation cache's folder, or none."""

from __future__ import annotations

import stat

import jax
import pytest

from lvmarl.runs import compile_cache
from lvmarl.runs.trusted_folder import UntrustedFolderWarning

KEYS = (
    "jax_enable_compilation_cache",
    "jax_compilation_cache_dir",
    "jax_persistent_cache_min_compile_time_secs",
)


@pytest.fixture
def restore_jax_config():
    saved = {key: getattr(jax.config, key) for key in KEYS}
    yield
    for key, value in saved.items():
        jax.config.update(key, value)


def test_a_folder_is_used_and_created(tmp_path, restore_jax_config):
    folder = tmp_path / "cache" / "xla"
    assert compile_cache.configure(str(folder)) == str(folder)
    assert folder.is_dir()
    assert jax.config.jax_compilation_cache_dir == str(folder)
    assert jax.config.jax_enable_compilation_cache


def test_default_keeps_a_folder_chosen_before(tmp_path, restore_jax_config, monkeypatch):
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "chosen"))
    assert compile_cache.configure("default") == str(tmp_path / "chosen")


def test_default_is_a_user_cache_folder(tmp_path, restore_jax_config, monkeypatch):
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    jax.config.update("jax_compilation_cache_dir", None)
    assert compile_cache.configure("default") == str(tmp_path / "lvmarl" / "xla")


def test_off_disables_the_cache(restore_jax_config):
    assert compile_cache.configure("off") is None
    assert not jax.config.jax_enable_compilation_cache


def test_every_program_is_kept(tmp_path, restore_jax_config):
    """A run's start makes dozens of small eager programs (the environment's constructor, the
    evaluation's keys); reading them back is faster than compiling them again."""
    compile_cache.configure(str(tmp_path))
    assert jax.config.jax_persistent_cache_min_compile_time_secs == 0.0


def test_the_command_line_turns_the_cache_on_before_building_the_task(
    tmp_path, restore_jax_config, monkeypatch, capsys
):
    """So that the task constructor's programs are cached as well."""
    from lvmarl import cli
    from lvmarl.config import train as training_config
    from lvmarl.config.engine import ConfigError

    seen = {}

    def make_config_and_task(values):
        seen["folder"] = jax.config.jax_compilation_cache_dir
        seen["enabled"] = jax.config.jax_enable_compilation_cache
        raise ConfigError("stop before the task is built")

    monkeypatch.setattr(training_config, "make_config_and_task", make_config_and_task)
    folder = tmp_path / "cache"
    code = cli.main(["train", f"compile_cache={folder}", f"out={tmp_path / 'run'}"])
    assert code == 2 and "stop before the task is built" in capsys.readouterr().err
    assert seen == {"folder": str(folder), "enabled": True}
    assert not (tmp_path / "run").exists()


def test_folders_are_created_for_this_user_alone(tmp_path, restore_jax_config):
    folder = tmp_path / "a" / "b"
    assert compile_cache.configure(str(folder)) == str(folder)
    assert [stat.S_IMODE(p.stat().st_mode) for p in (tmp_path / "a", folder)] == [0o700, 0o700]


@pytest.mark.parametrize("mode", [0o777, 0o770, 0o1777])
def test_a_folder_others_can_write_to_is_not_used(tmp_path, restore_jax_config, mode):
    """Even with the sticky bit: others could add executables under the cache's names."""
    folder = tmp_path / "shared"
    folder.mkdir()
    folder.chmod(mode)
    with pytest.warns(UntrustedFolderWarning, match=f"{folder}: others can write to it"):
        assert compile_cache.configure(str(folder)) is None
    assert not jax.config.jax_enable_compilation_cache


def test_a_folder_under_one_others_can_write_to_is_not_used(tmp_path, restore_jax_config):
    """Whoever can write above the folder can rename it and put another in its place; the
    sticky bit (/tmp) forbids that, so such a folder above is accepted."""
    for mode, used in ((0o777, False), (0o1777, True)):
        above = tmp_path / f"above-{mode:o}"
        above.mkdir()
        above.chmod(mode)
        folder = above / "cache"
        if used:
            assert compile_cache.configure(str(folder)) == str(folder)
        else:
            with pytest.warns(UntrustedFolderWarning, match=f"{above}: others can write"):
                assert compile_cache.configure(str(folder)) is None


def test_a_link_to_a_folder_others_can_write_to_is_not_used(tmp_path, restore_jax_config):
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    link = tmp_path / "mine"
    link.symlink_to(shared)
    with pytest.warns(UntrustedFolderWarning, match=f"{shared}: others can write"):
        assert compile_cache.configure(str(link)) is None

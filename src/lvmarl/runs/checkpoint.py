"""Checkpoints of a run: the complete training state of every seed, in ``RUN_DIR/checkpoints``.

A checkpoint is one orbax step folder ``checkpoints/<iteration>/`` with two items:

- ``state``: the state pytree (``LearnerState`` of every seed, and the rollout state: for a JAX
  task the ``RolloutState`` with the environment states, for a host task the action-sampling
  keys), written by orbax's standard pytree handler;
- ``meta``: a JSON document: the format name and version, the digest of the configuration it
  belongs to, a SHA-256 checksum of the state's contents, and the loop's bookkeeping (iteration,
  evaluation history, seed status, how many bytes of ``metrics.csv`` it covers...);
- for a host task whose environments could be saved, ``environments``: a flat dictionary of
  arrays (``HostRollout.save_environments``), its layout and checksum in the meta's ``items``.

Format versions: 1 has ``state`` and ``meta``. 2 is a host task's checkpoint: the rollout part
of the state has the recurrent networks' hidden states (a recurrent run), the meta's
``environments`` says whether the environments were saved, and the ``environments`` item holds
them where they were. A JAX task's checkpoint has nothing of version 2 and is still written as
version 1, so that a version of lvmarl that reads only version 1 reads it. A version-1 host
checkpoint resumes with fresh episodes, as it always did.

orbax writes a step into a temporary folder and renames it when complete, so a crash during a
write leaves the previous checkpoints whole (the temporary folder is removed the next time the
run is opened for writing). Every way a checkpoint can be unreadable (corrupted, truncated,
another format version, another configuration) is a ``CheckpointError``: a one-line message.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

from lvmarl import __version__
from lvmarl.config.engine import ConfigError, to_dict

FORMAT = "lvmarl-checkpoint"
FORMAT_VERSION = 2
# the versions this lvmarl reads
READ_VERSIONS = (1, 2)
CHECKPOINT_DIR = "checkpoints"
# Keys that change neither the numbers nor the state's layout: a run keeps its checkpoints when
# it is resumed from another folder name or without the progress bar.
_UNHASHED_KEYS = ("out", "progress", "logger")


class CheckpointError(ConfigError):
    """A checkpoint or run folder that cannot be used; the message is one line."""


def config_digest(config: Any) -> str:
    """SHA-256 of the configuration, without the keys that do not affect a run's numbers."""
    values = {k: v for k, v in to_dict(config).items() if k not in _UNHASHED_KEYS}
    return hashlib.sha256(json.dumps(values, sort_keys=True).encode()).hexdigest()


def tree_digest(tree: Any) -> str:
    """SHA-256 over every leaf of ``tree``: its path, dtype, shape and bytes."""
    digest = hashlib.sha256()
    leaves, _ = jax.tree_util.tree_flatten_with_path(jax.device_get(tree))
    for path, leaf in leaves:
        array = np.ascontiguousarray(np.asarray(leaf))
        digest.update(jax.tree_util.keystr(path).encode())
        digest.update(f"{array.dtype.str}{array.shape}".encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


def abstract(tree: Any) -> Any:
    """Shapes and dtypes of ``tree``'s leaves (the restore target)."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype), tree)


def _first_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return f"{type(error).__name__}: {text[0]}" if text else type(error).__name__


class _Quiet:
    """Silence orbax's and absl's log records (a failed read is reported as one line)."""

    def __enter__(self):
        self._levels = {}
        for name in ("absl", "orbax"):
            logger = logging.getLogger(name)
            self._levels[name] = logger.level
            logger.setLevel(logging.CRITICAL)
        return self

    def __exit__(self, *exc: object) -> None:
        for name, level in self._levels.items():
            logging.getLogger(name).setLevel(level)


class Checkpoints:
    """The checkpoints of one run folder.

    keep: how many to keep (the oldest are deleted after a newer one is complete);
    writable: False opens the folder for reading only (nothing is created or cleaned up).
    """

    def __init__(self, run_dir: Path, keep: int = 2, writable: bool = True):
        import orbax.checkpoint as ocp

        self._ocp = ocp
        self.directory = Path(run_dir).absolute() / CHECKPOINT_DIR
        self.writable = writable
        if not writable and not self.directory.is_dir():
            self._manager = None
            return
        with _Quiet():
            options = ocp.CheckpointManagerOptions(
                save_interval_steps=1 if writable else 0,
                enable_async_checkpointing=False,
                create=writable,
                read_only=not writable,
                cleanup_tmp_directories=writable,
                preservation_policy=ocp.checkpoint_managers.LatestN(n=keep),
                atomicity_options=ocp.options.AtomicityOptions(
                    mode=ocp.options.AtomicityMode.ATOMIC_RENAME
                ),
            )
            self._manager = ocp.CheckpointManager(self.directory, options=options)

    def steps(self) -> list[int]:
        """The iterations of the complete checkpoints, oldest first."""
        if self._manager is None:
            return []
        self._manager.reload()
        return sorted(self._manager.all_steps())

    def path(self, step: int) -> Path:
        return self.directory / str(step)

    def save(
        self,
        step: int,
        tree: Any,
        meta: dict[str, Any],
        items: Mapping[str, Mapping[str, np.ndarray]] | None = None,
        version: int = FORMAT_VERSION,
    ) -> Path:
        """Write checkpoint ``step`` (complete, or not at all); returns its folder.

        items: further items, each a flat dictionary of arrays whose layout (shapes, dtypes) and
        checksum the meta records (``restore_item`` reads one back); version: the format
        version the checkpoint is written as (see the module docstring).
        """
        ocp = self._ocp
        tree = jax.device_get(tree)
        items = {
            name: {k: np.asarray(v) for k, v in item.items()}
            for name, item in (items or {}).items()
        }
        meta = dict(
            meta,
            format=FORMAT,
            format_version=version,
            lvmarl_version=__version__,
            iteration=step,
            state_sha256=tree_digest(tree),
        )
        if items:
            meta["items"] = {
                name: {
                    "layout": {k: [list(v.shape), v.dtype.str] for k, v in item.items()},
                    "sha256": tree_digest(item),
                }
                for name, item in items.items()
            }
        saved = {name: ocp.args.StandardSave(item) for name, item in items.items()}
        with _Quiet():
            self._manager.save(
                step,
                args=ocp.args.Composite(
                    state=ocp.args.StandardSave(tree), meta=ocp.args.JsonSave(meta), **saved
                ),
                force=True,
            )
            self._manager.wait_until_finished()
        return self.path(step)

    def delete(self, step: int) -> None:
        with _Quiet():
            self._manager.delete(step)

    def read_meta(self, step: int, digest: str | None = None) -> dict[str, Any]:
        """The meta document of checkpoint ``step``, checked: format, version and (when
        ``digest`` is given) the configuration digest."""
        where = self.path(step)
        ocp = self._ocp
        try:
            with _Quiet():
                restored = self._manager.restore(
                    step, args=ocp.args.Composite(meta=ocp.args.JsonRestore())
                )
            meta = restored.meta
        except Exception as error:  # any failure to read is the same refusal
            raise CheckpointError(
                f"checkpoint {str(where)!r} cannot be read ({_first_line(error)})"
            ) from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise CheckpointError(f"{str(where)!r} is not an lvmarl checkpoint")
        version = meta.get("format_version")
        if version not in READ_VERSIONS:
            raise CheckpointError(
                f"checkpoint {str(where)!r} has format version {version!r}; this lvmarl "
                f"({__version__}) reads version {' or '.join(map(str, READ_VERSIONS))}"
            )
        if digest is not None and meta.get("config_digest") != digest:
            raise CheckpointError(
                f"checkpoint {str(where)!r} belongs to another configuration than "
                f"{str(self.directory.parent / 'config.yaml')!r} (their digests differ)"
            )
        return meta

    def restore(self, step: int, target: Any, digest: str | None = None) -> tuple[Any, dict]:
        """The state (shaped like ``target``, a tree of arrays or ShapeDtypeStructs) and the meta
        of checkpoint ``step``, after checking the meta and the state's checksum."""
        meta = self.read_meta(step, digest)
        where = self.path(step)
        ocp = self._ocp
        try:
            with _Quiet():
                restored = self._manager.restore(
                    step,
                    args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract(target))),
                )
            state = restored.state
        except Exception as error:
            raise CheckpointError(
                f"checkpoint {str(where)!r} cannot be read ({_first_line(error)})"
            ) from None
        state = jax.tree.map(jax.numpy.asarray, state)  # device arrays, as a run holds them
        if jax.tree.structure(state) != jax.tree.structure(target):
            raise CheckpointError(f"checkpoint {str(where)!r} holds another state layout")
        if tree_digest(state) != meta.get("state_sha256"):
            raise CheckpointError(
                f"checkpoint {str(where)!r} is corrupted: its checksum does not match its contents"
            )
        return state, meta

    def restore_item(self, step: int, name: str, meta: dict[str, Any]) -> dict[str, np.ndarray]:
        """The item ``name`` of checkpoint ``step`` (``save``'s ``items``) as NumPy arrays, after
        checking its checksum; ``meta``: the checkpoint's (``read_meta``)."""
        where = self.path(step)
        record = meta.get("items", {}).get(name)
        if not isinstance(record, dict):
            raise CheckpointError(f"checkpoint {str(where)!r} has no {name!r}")
        try:
            target = {
                k: jax.ShapeDtypeStruct(tuple(shape), np.dtype(dtype))
                for k, (shape, dtype) in record["layout"].items()
            }
            with _Quiet():
                restored = self._manager.restore(
                    step,
                    args=self._ocp.args.Composite(**{name: self._ocp.args.StandardRestore(target)}),
                )
            item = {k: np.asarray(v) for k, v in restored[name].items()}
        except Exception as error:
            raise CheckpointError(
                f"checkpoint {str(where)!r} cannot be read ({_first_line(error)})"
            ) from None
        if set(item) != set(target) or tree_digest(item) != record.get("sha256"):
            raise CheckpointError(
                f"checkpoint {str(where)!r} is corrupted: the checksum of its {name!r} does "
                "not match its contents"
            )
        return item

    def close(self) -> None:
        if self._manager is not None:
            self._manager.close()

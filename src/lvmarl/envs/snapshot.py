"""Saving a host environment's complete state as bytes, and putting it back (exact resume).

``save_env(env)`` gives the bytes of ``env.get_state()`` where the environment defines
``get_state`` / ``set_state`` (``MaMuJoCoEnv``, ``ParallelEnvAdapter``), and of the environment
object itself otherwise; ``load_env(env, data)`` returns the environment to step on: ``env``
with its state set, or the unpickled object that replaces it.

The bytes are a pickle, with one change. Gymnasium's ``EzPickle`` (which Gymnasium and
PettingZoo environments inherit) pickles an object as its constructor's arguments, so an
unpickled environment is a fresh one, not the one that was saved. Here such an object is
rebuilt from its arguments (which gives it its own resources) and then given every attribute
the saved one had, its simulation state included. pygame objects (the surfaces and fonts an
environment draws its frames with) are not saved: they hold no simulation state, and the
rebuilt object has its own. Anything else that cannot be pickled (an open file, a handle to
a simulator in another process) makes ``save_env`` raise ``EnvStateError``; the run then
resumes with fresh episodes (docs/checkpoints.md).

Loading the bytes runs the pickle's code, as loading any pickle does: they belong in the run's
own checkpoints, read by the user who wrote them.
"""

from __future__ import annotations

import io
import pickle
from typing import Any


class EnvStateError(Exception):
    """An environment whose state cannot be saved; the message is one line."""


def _is_display(value: Any) -> bool:
    return type(value).__module__.split(".")[0] == "pygame"


def _rebuild(cls: type, args: tuple, kwargs: dict) -> Any:
    return cls(*args, **kwargs)


def _set_attributes(obj: Any, attributes: dict[str, Any]) -> None:
    obj.__dict__.update(attributes)


class _Pickler(pickle.Pickler):
    """``pickle.Pickler`` that saves an ``EzPickle`` object's attributes, not only its
    constructor's arguments."""

    def reducer_override(self, obj: Any) -> Any:
        if isinstance(obj, type) or not hasattr(obj, "_ezpickle_args"):
            return NotImplemented
        attributes = {k: v for k, v in vars(obj).items() if not _is_display(v)}
        arguments = (type(obj), obj._ezpickle_args, obj._ezpickle_kwargs)
        return _rebuild, arguments, attributes, None, None, _set_attributes


def dumps(value: Any) -> bytes:
    """The bytes of ``value`` (see the module docstring); raises ``EnvStateError``."""
    buffer = io.BytesIO()
    try:
        _Pickler(buffer, protocol=pickle.HIGHEST_PROTOCOL).dump(value)
    except Exception as error:  # whatever pickling raises, the state cannot be saved
        text = str(error).strip().splitlines()
        raise EnvStateError(f"{type(error).__name__}: {text[0] if text else ''}") from None
    return buffer.getvalue()


def save_env(env: Any) -> bytes:
    """The complete state of ``env`` as bytes; raises ``EnvStateError`` where it cannot be
    saved."""
    get_state = getattr(env, "get_state", None)
    return dumps(get_state() if callable(get_state) and hasattr(env, "set_state") else env)


def load_env(env: Any, data: bytes) -> Any:
    """The environment ``save_env`` saved as ``data``, continuing where it was: ``env`` with its
    state set (an environment with ``set_state``), or the saved object (``env`` is closed)."""
    state = pickle.loads(data)
    if callable(getattr(env, "get_state", None)) and hasattr(env, "set_state"):
        env.set_state(state)
        return env
    env.close()
    return state

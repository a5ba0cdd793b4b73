"""Reading pi0.5 checkpoints (LeRobot's pi05 format) for the ``pi05`` backbone: JSON and safetensors only.

A pi0.5 checkpoint is a directory or hub repo with ``config.json`` (``"type": "pi05"``) and ``model.safetensors``
whose keys are ``model.<PI05Pytorch parameter>``. Loading is strict: a missing or unreadable file, a missing or
unexpected key, or a shape mismatch is an error, never a silent random initialisation.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from types import SimpleNamespace

import torch
from safetensors import SafetensorError
from torch import Tensor, nn

from .deferred_weights import StoredTensor, assign_weights, stored_tensors

logger = logging.getLogger(__name__)

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"


class CheckpointUnreachableError(FileNotFoundError):
    """A checkpoint that is not a local directory and could not be downloaded (offline, unknown, gated repo)."""


def fetch_file(source: str | os.PathLike, filename: str, revision: str | None = None) -> Path:
    """``filename`` from a local checkpoint directory or a hub repo id (downloaded through the hub cache)."""
    path = Path(source)
    if path.is_dir():
        file = path / filename
        if not file.is_file():
            raise FileNotFoundError(f"No {filename} in the checkpoint directory {path}.")
        return file
    if path.suffix == ".safetensors" and filename == WEIGHTS_FILE:
        if not path.is_file():
            raise FileNotFoundError(f"pi0.5 weights file {path} does not exist.")
        return path
    from huggingface_hub import hf_hub_download
    from huggingface_hub.errors import RemoteEntryNotFoundError

    try:
        return Path(hf_hub_download(repo_id=str(source), filename=filename, revision=revision))
    except RemoteEntryNotFoundError as e:  # the repo is there and lacks the file (not: offline, uncached)
        raise FileNotFoundError(f"No {filename} in the hub repo {str(source)!r}.") from e
    except Exception as e:  # offline, unknown repo, gated repo, invalid id: all end the same way
        if _cached_as_absent(str(source), filename, revision):  # offline, but an earlier download found none
            raise FileNotFoundError(f"No {filename} in the hub repo {str(source)!r} (as cached).") from e
        raise CheckpointUnreachableError(
            f"Could not get {filename} of the checkpoint {str(source)!r}: it is not a local directory and "
            f"the hub download failed ({type(e).__name__}: {e})."
        ) from e


def _cached_as_absent(repo_id: str, filename: str, revision: str | None) -> bool:
    """Whether the hub cache records that ``repo_id`` has no ``filename`` (an online lookup that found none)."""
    from huggingface_hub import try_to_load_from_cache
    from huggingface_hub.file_download import _CACHED_NO_EXIST

    try:
        return try_to_load_from_cache(repo_id, filename, revision=revision) is _CACHED_NO_EXIST
    except Exception:  # not a valid repo id, or no cache: nothing recorded
        return False


def read_json_file(source: str | os.PathLike, filename: str, revision: str | None = None) -> dict | None:
    """Read a checkpoint's JSON object ``filename`` (a directory, or a hub repo at ``revision``), else None.

    None means the checkpoint has no such file. A file that is there but not a JSON object raises ``ValueError``,
    and a hub repo that could not be reached raises ``CheckpointUnreachableError`` with the download's error:
    neither is taken for "no such file".
    """
    try:
        file = fetch_file(source, filename, revision)
    except CheckpointUnreachableError:
        raise
    except FileNotFoundError:
        return None
    try:
        content = json.loads(file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"The {filename} of the checkpoint {str(source)!r} is unreadable ({e}).") from e
    if not isinstance(content, dict):
        raise ValueError(f"The {filename} of the checkpoint {str(source)!r} is not a JSON object.")
    return content


def checkpoint_config(source: str | os.PathLike, revision: str | None = None) -> dict | None:
    """Read a checkpoint's config.json (``read_json_file``); None when it has none."""
    return read_json_file(source, CONFIG_FILE, revision)


def checkpoint_type(source: str | os.PathLike, revision: str | None = None) -> str | None:
    """Return the policy ``type`` in a checkpoint's config.json (at ``revision``), or None when it has none."""
    config = checkpoint_config(source, revision)
    return None if config is None else config.get("type")


def read_pi05_state_dict(source: str | os.PathLike, pi05: nn.Module) -> dict[str, StoredTensor]:
    """Return the tensors of a pi0.5 checkpoint's model.safetensors, unread, keyed like ``PI05Pytorch.state_dict()``.

    LeRobot's own key fixes for older pi0.5 exports (openpi names, the lm_head / embedding tie) run first, on
    the keys as stored; they only read ``self.model.paligemma_with_expert``, so a stand-in holding ``pi05`` (a
    ``SizedPI05``) is enough. They run on one index tensor per key, so no weight is read here: in LeRobot 0.6.1
    they rename, drop or copy (``.clone()``) values, and a copy keeps its index; a fix that changed a value is
    refused. Then LeRobot's ``model.`` prefix is dropped.
    """
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    file = fetch_file(source, WEIGHTS_FILE)
    try:
        stored = stored_tensors(str(file))
    except (SafetensorError, OSError, ValueError) as e:
        raise RuntimeError(f"Could not read the pi0.5 weights {file}: {e}") from e
    keys = list(stored)
    indices = {key: torch.tensor(i) for i, key in enumerate(keys)}
    fixed = PI05Policy._fix_pytorch_state_dict_keys(SimpleNamespace(model=pi05), indices, None)
    changed = [
        key
        for key, index in fixed.items()
        if not (isinstance(index, Tensor) and index.dtype == torch.int64 and index.ndim == 0)
        or not 0 <= int(index) < len(keys)
    ]
    if changed:
        raise RuntimeError(
            f"LeRobot's pi0.5 key fixes changed the values of {changed[:3]}, not only their keys: this plugin reads "
            "each weight itself after those fixes and does not know this LeRobot version's. Use lerobot 0.6.1."
        )
    return {key.removeprefix("model."): stored[keys[int(index)]] for key, index in fixed.items()}


def load_pi05_weights(pi05: nn.Module, source: str | os.PathLike, fresh: dict[str, str]) -> None:
    """Load every tensor of the pi0.5 checkpoint ``source`` into ``pi05`` (a ``SizedPI05``), strictly.

    ``fresh`` names the method-specific parameters that the checkpoint cannot provide and how they were initialised;
    they are logged so that a run's log says which weights did not come from pi0.5.
    """
    state = read_pi05_state_dict(source, pi05)
    expected = pi05.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    mismatched = [
        f"{key}: checkpoint {tuple(state[key].shape)} vs model {tuple(expected[key].shape)}"
        for key in sorted(set(state) & set(expected))
        if state[key].shape != expected[key].shape
    ]
    if missing or unexpected or mismatched:
        raise RuntimeError(
            f"The pi0.5 checkpoint {source} does not fit this pi05 backbone: {len(missing)} missing keys "
            f"{missing[:5]}, {len(unexpected)} unexpected keys {unexpected[:5]}, {len(mismatched)} shape "
            f"mismatches {mismatched[:3]}. Set the pi05_* size fields (and max_action_dim) to the checkpoint's."
        )
    loaded = len(state)
    assign_weights(pi05, state)  # checked above: strict; consumes state
    logger.info(
        f"pi05 backbone initialised from the pi0.5 checkpoint {source}: all {loaded} tensors loaded. "
        f"Parameters the method adds, initialised here (not in pi0.5): "
        + (", ".join(f"{name} ({how})" for name, how in fresh.items()) or "none")
    )

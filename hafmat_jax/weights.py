"""Parameter files: pytrees of arrays as safetensors, with the model config as JSON metadata.

A pytree is stored flat: each leaf under its pytree path, the parts joined by ``/`` (dict keys as
they are, list/tuple indices by number, NamedTuple fields by name), e.g. ``decoders/normal/head/w``.
Files are written atomically (a temporary file in the same folder, fsync, ``os.replace``), so a
reader never sees half a file and a crash leaves the old file in place.
"""

import json
import os
import pathlib
import tempfile

import jax
import numpy as np
import safetensors
import safetensors.numpy

from hafmat_jax.errors import InputError

SEPARATOR = "/"
CONFIG_KEY = "config"


def _key_name(entry) -> str:
    """One part of a pytree path as a string: a dict key, a sequence index or an attribute name."""
    if isinstance(entry, jax.tree_util.DictKey):
        name = str(entry.key)
    elif isinstance(entry, jax.tree_util.SequenceKey):
        name = str(entry.idx)
    elif isinstance(entry, jax.tree_util.GetAttrKey):
        name = entry.name
    elif isinstance(entry, jax.tree_util.FlattenedIndexKey):
        name = str(entry.key)
    else:
        name = str(entry)
    if SEPARATOR in name or not name:
        raise ValueError(f"pytree key {name!r} is empty or contains {SEPARATOR!r}; cannot name it")
    return name


def _path_leaves(tree) -> list[tuple[str, object]]:
    """The leaves of `tree` with their "/"-joined path names, in pytree order."""
    pairs, _ = jax.tree_util.tree_flatten_with_path(tree)
    return [(SEPARATOR.join(_key_name(entry) for entry in path), leaf) for path, leaf in pairs]


def flatten_params(tree) -> dict[str, np.ndarray]:
    """Flattens a pytree of arrays into named numpy arrays.

    Args:
        tree: nested dicts / lists / tuples / NamedTuples of arrays (jax or numpy).

    Returns:
        {path: array}: keys are the pytree paths joined by "/"; values are host numpy arrays.
    """
    flat = {}
    for name, leaf in _path_leaves(tree):
        flat[name] = np.asarray(jax.device_get(leaf))
    return flat


def _lists_from_numbered_dicts(node):
    """Turns dicts whose keys are exactly "0".."n-1" back into lists, bottom up."""
    if not isinstance(node, dict):
        return node
    node = {key: _lists_from_numbered_dicts(value) for key, value in node.items()}
    if node and sorted(node) == sorted(str(i) for i in range(len(node))):
        return [node[str(i)] for i in range(len(node))]
    return node


def unflatten_params(flat: dict[str, np.ndarray]):
    """Rebuilds nested dicts (and lists, for runs of keys "0".."n-1") from "/"-joined names.

    Without a template the container types are guessed: NamedTuples and tuples come back as dicts
    and lists. `load_params(path, like=...)` restores the exact structure of `like`.

    Args:
        flat: {path: array} as made by `flatten_params`.

    Returns:
        The nested pytree.
    """
    root: dict = {}
    for name, value in flat.items():
        parts = name.split(SEPARATOR)
        node = root
        for part in parts[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ValueError(f"parameter name {name!r} clashes with a leaf at {part!r}")
            node = child
        if parts[-1] in node:
            raise ValueError(f"parameter name {name!r} clashes with a subtree of the same name")
        node[parts[-1]] = value
    return _lists_from_numbered_dicts(root)


def save_params(path, params, config: dict | None = None) -> None:
    """Writes a parameter pytree to a safetensors file, atomically.

    Args:
        path: the file to write (its folder must exist).
        params: a pytree of arrays.
        config: optional JSON-serialisable dict, stored in the file's metadata under "config".
    """
    path = pathlib.Path(path)
    # np.require, not np.ascontiguousarray: the latter turns 0-d arrays (step counters) into 1-d.
    tensors = {
        name: np.require(array, requirements="C") for name, array in flatten_params(params).items()
    }
    metadata = None
    if config is not None:
        try:
            metadata = {CONFIG_KEY: json.dumps(config, sort_keys=True)}
        except TypeError as error:
            raise InputError(f"config for {path}: not JSON-serialisable ({error})") from None
    atomic_write(path, safetensors.numpy.save(tensors, metadata=metadata))


def _read_umask() -> int:
    mask = os.umask(0o022)  # the only portable way to read it: set, then put it back
    os.umask(mask)
    return mask


_UMASK = _read_umask()
"""The process's umask, read once at import (before any threads write files)."""


def atomic_write(path, data: bytes | str) -> None:
    """Writes a file so that readers see the old file or the whole new one, never a part.

    The bytes go to a temporary file in the same folder, which is fsync'ed and renamed over `path`;
    the folder is fsync'ed so the rename survives a crash. On any error (a full disk included) the
    temporary file is removed and the old file, if any, is left as it was.

    Args:
        path: the file to write; its folder must exist.
        data: the whole content (str is written as UTF-8).

    Raises:
        InputError: the folder does not exist.
        OSError: the write failed (e.g. ENOSPC); nothing at `path` changed.
    """
    path = pathlib.Path(path)
    payload = data.encode() if isinstance(data, str) else data
    folder = path.parent if str(path.parent) else pathlib.Path(".")
    if not folder.is_dir():
        raise InputError(f"{path}: folder {folder} does not exist")
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    try:
        # mkstemp makes the file 0600; give it the mode a plain open() would (0666 & ~umask).
        os.fchmod(handle, 0o666 & ~_UMASK)
        with os.fdopen(handle, "wb") as file:
            file.write(payload)
            file.flush()
            os.fsync(file.fileno())
        os.replace(temporary, path)
    except BaseException:
        if os.path.exists(temporary):
            os.remove(temporary)
        raise
    fsync_dir(folder)


def fsync_dir(folder) -> None:
    """Make renames inside `folder` durable (POSIX); harmless where folders cannot be opened."""
    try:
        directory = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(directory)
    except OSError:
        pass
    finally:
        os.close(directory)


def _open(path):
    path = pathlib.Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such parameter file")
    try:
        return safetensors.safe_open(str(path), framework="np")
    except Exception as error:
        raise InputError(f"{path}: not a readable safetensors file ({error})") from None


def _read_flat(path) -> dict[str, np.ndarray]:
    with _open(path) as file:
        try:
            return {name: file.get_tensor(name) for name in file.keys()}
        except Exception as error:
            raise InputError(f"{path}: corrupt safetensors file ({error})") from None


def load_params(path, like=None):
    """Reads a parameter file written by `save_params`.

    Args:
        path: the safetensors file.
        like: optional template pytree (arrays or `jax.ShapeDtypeStruct`s). When given, every name
            and shape in the file must match it; the result has `like`'s exact structure and dtypes.

    Returns:
        The parameter pytree of numpy arrays.

    Raises:
        InputError: the file is missing or unreadable, or (with `like`) the first mismatching name:
            a missing key, an unexpected key, or a shape mismatch.
    """
    flat = _read_flat(path)
    if like is None:
        return unflatten_params(flat)
    expected = _path_leaves(like)
    expected_names = {name for name, _ in expected}
    template = dict(expected)
    for name in sorted(expected_names | set(flat)):
        if name not in flat:
            raise InputError(f"{path}: missing parameter {name!r}")
        if name not in expected_names:
            raise InputError(f"{path}: unexpected parameter {name!r}")
        want = tuple(template[name].shape)
        if tuple(flat[name].shape) != want:
            raise InputError(
                f"{path}: parameter {name!r} has shape {tuple(flat[name].shape)}, expected {want}"
            )
    leaves = [np.asarray(flat[name], dtype=template[name].dtype) for name, _ in expected]
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(like), leaves)


def load_config(path) -> dict | None:
    """The config dict stored in a parameter file's metadata, or None if it has none."""
    with _open(path) as file:
        metadata = file.metadata() or {}
    if CONFIG_KEY not in metadata:
        return None
    try:
        return json.loads(metadata[CONFIG_KEY])
    except json.JSONDecodeError as error:
        raise InputError(f"{path}: config metadata is not valid JSON ({error})") from None

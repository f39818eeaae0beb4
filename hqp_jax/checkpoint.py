"""Crash-safe files for long-running jobs (sweeps, gain tuning, RL training).

Every write goes to a temporary file in the same directory, is flushed and ``fsync``-ed, then
renamed over the target with ``os.replace`` (atomic on POSIX): a job killed at any instant
leaves either the old file or the new one, never a truncated one. A rerun reads what exists
and continues from there.

* :func:`write_text` / :func:`write_bytes` — atomic file writes.
* :func:`pin_config` — the run definition stored next to the results; a rerun with another
  one is detected (so results of two definitions are never mixed).
* :func:`save_tree` / :func:`load_tree` — a pytree of arrays (and Python scalars) as one
  ``.npz`` (leaves in ``tree_flatten`` order) plus a JSON ``meta`` dict; ``load_tree`` needs a
  template pytree of the same structure (e.g. the freshly initialised state of the job).
"""

from __future__ import annotations

import io
import json
import os
import pathlib
import tempfile

import numpy as np


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file in the same directory + rename)."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    write_bytes(path, text.encode("utf-8"))


def pin_config(path: str | os.PathLike, cfg: dict) -> dict | None:
    """Store the JSON-able run definition ``cfg`` at ``path`` if absent (atomically).

    Returns ``None`` when ``path`` now holds ``cfg``, else the different definition stored there
    (the caller refuses to continue).
    """
    path = pathlib.Path(path)
    if path.exists():
        old = json.loads(path.read_text())
        return None if old == cfg else old
    write_text(path, json.dumps(cfg, indent=1))
    return None


def save_tree(path: str | os.PathLike, tree, meta: dict | None = None) -> None:
    """Save the leaves of a pytree (numpy-convertible) and a JSON-able ``meta`` dict atomically.

    The tree structure is not stored: :func:`load_tree` takes a template of the same structure.
    """
    import jax

    leaves = jax.tree.leaves(tree)
    buf = io.BytesIO()
    arrays = {f"leaf_{i:05d}": np.asarray(x) for i, x in enumerate(leaves)}
    arrays["__meta__"] = np.frombuffer(json.dumps(meta or {}).encode("utf-8"), dtype=np.uint8)
    np.savez(buf, **arrays)
    write_bytes(path, buf.getvalue())


def load_tree(path: str | os.PathLike, template):
    """``(tree, meta)`` from :func:`save_tree`, with the structure (and dtypes) of ``template``.

    Raises:
        ValueError: the file's leaf count or a leaf's shape does not match the template.
    """
    import jax

    leaves, treedef = jax.tree.flatten(template)
    with np.load(pathlib.Path(path)) as z:
        meta = json.loads(bytes(z["__meta__"]).decode("utf-8"))
        names = sorted(k for k in z.files if k.startswith("leaf_"))
        if len(names) != len(leaves):
            raise ValueError(
                f"{path}: {len(names)} leaves stored, the template has {len(leaves)}")
        out = []
        for name, ref in zip(names, leaves, strict=True):
            a = z[name]
            ref = np.asarray(ref)
            if a.shape != ref.shape:
                raise ValueError(f"{path}: leaf {name} has shape {a.shape}, expected {ref.shape}")
            out.append(a.astype(ref.dtype))
    return jax.tree.unflatten(treedef, out), meta

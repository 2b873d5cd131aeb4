"""An on-disk cache of what a process finds once per problem structure and would otherwise
find again in every new process: the LM solver's structural sparsity pattern of the residual
Jacobian (solve/gauss_newton.py), about a second of dense Jacobians on the paper's walk.

Where: the directory named by the environment variable TORCHGAIT_CACHE_DIR; unset, the
user's cache directory ($XDG_CACHE_HOME/torchgait, else ~/.cache/torchgait). Set it to the
empty string, "off" or "none" to turn the cache off. Deleting the directory is always safe.

Entries are keyed by what they depend on and by a fingerprint of torchgait's own source
files and torch's version, so editing the library or upgrading torch starts afresh. Their
users still check what they load (the pattern is verified at a new point before use) and
find it again where the check fails; an entry that cannot be read, or a directory that
cannot be written, only costs the time the cache would have saved.
"""

from __future__ import annotations

import hashlib
import io
import os
import tempfile
from pathlib import Path

import torch

ENV = "TORCHGAIT_CACHE_DIR"
_OFF = ("", "off", "none")
_FINGERPRINT: str | None = None


def cache_dir() -> Path | None:
    """The cache directory (not created here), or None when the cache is off."""
    value = os.environ.get(ENV)
    if value is not None:
        return None if value.strip().lower() in _OFF else Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "torchgait"


def source_fingerprint() -> str:
    """sha256 (hex) of torchgait's .py files (paths and contents) and torch's version."""
    global _FINGERPRINT
    if _FINGERPRINT is None:
        root = Path(__file__).resolve().parent
        h = hashlib.sha256(torch.__version__.encode())
        for p in sorted(root.rglob("*.py")):
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
        _FINGERPRINT = h.hexdigest()
    return _FINGERPRINT


def entry_path(kind: str, key) -> Path | None:
    """The file of the entry `key` (any value with a stable repr) of `kind` (a file-name
    word), or None when the cache is off."""
    d = cache_dir()
    if d is None:
        return None
    digest = hashlib.sha256(f"{source_fingerprint()}\n{key!r}".encode()).hexdigest()[:32]
    return d / kind / f"{digest}.pt"


def load(kind: str, key):
    """The object stored under (kind, key), or None (off, absent, unreadable, or stored
    under another key that hashed alike)."""
    path = entry_path(kind, key)
    if path is None or not path.is_file():
        return None
    try:
        stored = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:       # truncated, corrupted or from an incompatible torch: not an error
        return None
    if not isinstance(stored, dict) or stored.get("key") != repr(key):
        return None
    return stored.get("value")


def save(kind: str, key, value) -> Path | None:
    """Store value (tensors, numbers, strings, lists, tuples, dicts: what torch.load's
    weights_only accepts) under (kind, key), atomically (a reader sees the old entry or the
    new one, never half of it). Returns the file, or None when the cache is off or the
    directory cannot be written."""
    path = entry_path(kind, key)
    if path is None:
        return None
    buf = io.BytesIO()
    torch.save({"key": repr(key), "value": value}, buf)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=".pt")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(buf.getvalue())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    except OSError:
        return None
    return path


def entries() -> list[Path]:
    """The entry files in the cache (every kind), sorted; empty when it is off or absent."""
    d = cache_dir()
    if d is None or not d.is_dir():
        return []
    return sorted(p for p in d.glob("*/*.pt") if p.is_file())


def clear() -> int:
    """Delete every entry file (and the kinds' folders they leave empty); the files of other
    programs in a shared directory are not touched. Returns how many entries were deleted."""
    gone = 0
    for p in entries():
        try:
            p.unlink()
            gone += 1
        except FileNotFoundError:   # another process deleted it first
            pass
        try:
            p.parent.rmdir()        # only when empty
        except OSError:
            pass
    return gone


__all__ = ["ENV", "cache_dir", "clear", "entries", "entry_path", "load", "save",
           "source_fingerprint"]

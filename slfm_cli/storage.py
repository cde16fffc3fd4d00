"""Storage a cluster shares: the folder a sweep on Ray keeps its runs and results in, named by a path
every node mounts (a shared filesystem) or an fsspec URL (`s3://`, `gs://`, `file://`, any fsspec or
pyarrow filesystem).

Only what every object store offers is used: whole files read and written, listing, deletion and a
server-side move. A file appears whole or not at all: it is written to a temporary sibling and moved
onto its name (a rename on a filesystem, a copy on an object store: both atomic). A checkpoint (its
train state, log and model, which must match) is pushed as one unit in the way `checkpoint.save`
writes one (see `push_checkpoint`).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import posixpath
import uuid
from dataclasses import dataclass
from pathlib import Path

from .core.config import ConfigError

UPLOAD_DIR = ".checkpoint-upload"  # a checkpoint being pushed; committed once COMMITTED is in it
COMMITTED = "COMMITTED"
RECORDS = ".sweep"


class StorageError(ConfigError):
    """Storage that cannot be reached or is not shared by every node."""


def is_url(location: str) -> bool:
    return "://" in location


@functools.cache
def _filesystem(url: str):
    import fsspec

    try:
        return fsspec.core.url_to_fs(url)
    except (ImportError, ValueError) as exc:  # an unknown protocol, or its package missing
        raise StorageError(f"storage {url}: {str(exc).splitlines()[0]}") from None


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@dataclass(frozen=True)
class Storage:
    """A folder of shared storage: an absolute path or a URL. Pickles as its name alone (Ray tasks)."""

    url: str

    @property
    def fs(self):
        return _filesystem(self.url)[0]

    @property
    def root(self) -> str:
        return _filesystem(self.url)[1]

    def join(self, *parts: str) -> Storage:
        return Storage(posixpath.join(self.url, *parts))

    def path(self, name: str = "") -> str:
        return posixpath.join(self.root, name) if name else self.root

    def exists(self, name: str) -> bool:
        return self.fs.exists(self.path(name))

    def read_bytes(self, name: str) -> bytes | None:
        try:
            return self.fs.cat_file(self.path(name))
        except FileNotFoundError:
            return None

    def _publish(self, tmp: str, name: str) -> None:
        self.fs.mv(tmp, self.path(name))

    def _temporary(self, name: str) -> str:
        head, tail = posixpath.split(self.path(name))
        self.fs.makedirs(head, exist_ok=True)
        return posixpath.join(head, f".{tail}.{uuid.uuid4().hex}.tmp")

    def write_bytes(self, name: str, data: bytes) -> None:
        tmp = self._temporary(name)
        try:
            self.fs.pipe_file(tmp, data)
            self._publish(tmp, name)
        finally:
            if self.fs.exists(tmp):
                self.fs.rm(tmp)

    def upload(self, local: Path, name: str) -> None:
        tmp = self._temporary(name)
        try:
            self.fs.put_file(str(local), tmp)
            self._publish(tmp, name)
        finally:
            if self.fs.exists(tmp):
                self.fs.rm(tmp)

    def download(self, name: str, local: Path) -> None:
        """Copy a stored file into place locally (a temporary sibling renamed onto `local`)."""
        local.parent.mkdir(parents=True, exist_ok=True)
        tmp = local.with_name(f".{local.name}.{uuid.uuid4().hex}.tmp")
        try:
            self.fs.get_file(self.path(name), str(tmp))
            os.replace(tmp, local)
        finally:
            tmp.unlink(missing_ok=True)

    def move(self, name: str, to: str) -> None:
        self.fs.mv(self.path(name), self.path(to))

    def remove(self, name: str) -> None:
        if self.fs.exists(self.path(name)):
            self.fs.rm(self.path(name), recursive=True)

    def files(self) -> list[str]:
        """Every stored file under this folder, as paths relative to it (none: the folder is missing)."""
        root = self.root.rstrip("/")
        try:
            found = self.fs.find(root)
        except FileNotFoundError:
            return []
        return sorted(posixpath.relpath(self.fs._strip_protocol(p), root) for p in found)


def push_checkpoint(snapshot: Path, remote: Storage, names: tuple[str, ...]) -> None:
    """Publish the checkpoint files in `snapshot` (in the order of `names`, the model last) as one unit,
    as `checkpoint.save` commits one: uploaded complete into REMOTE/.checkpoint-upload/, committed by
    writing COMMITTED there, then moved onto their names and the upload folder removed.
    `finish_push` completes a push that was cut off at any point."""
    finish_push(remote, names)
    present = [name for name in names if (snapshot / name).is_file()]
    for name in present:
        remote.upload(snapshot / name, f"{UPLOAD_DIR}/{name}")
    manifest = {name: sha256_file(snapshot / name) for name in present}
    remote.write_bytes(f"{UPLOAD_DIR}/{COMMITTED}", json.dumps(manifest, sort_keys=True).encode())
    finish_push(remote, names)


def finish_push(remote: Storage, names: tuple[str, ...]) -> None:
    """Roll a committed push forward (move its files into place), discard an uncommitted one."""
    if remote.exists(f"{UPLOAD_DIR}/{COMMITTED}"):
        for name in names:
            if remote.exists(f"{UPLOAD_DIR}/{name}"):
                remote.move(f"{UPLOAD_DIR}/{name}", name)
    remote.remove(UPLOAD_DIR)


def pull_checkpoint(remote: Storage, local: Path, names: tuple[str, ...]) -> list[str]:
    """The stored checkpoint of a run copied into the local run folder; the names of the files copied."""
    finish_push(remote, names)
    copied = [name for name in names if remote.exists(name)]
    for name in copied:
        remote.download(name, local / name)
    return copied

"""Artifact storage behind a small interface (a local directory now; S3 later). Writes are atomic:
data goes to a temporary name and is renamed into place, so a reader never sees half a file."""

from __future__ import annotations

import hashlib
import os
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path, PurePosixPath
from typing import BinaryIO, Protocol


class StorageError(Exception):
    """A storage key is invalid or an object is missing."""


class Storage(Protocol):
    def writer(self, key: str) -> contextmanager: ...
    def put_file(self, key: str, src: Path) -> None: ...
    def local_path(self, key: str) -> Path: ...
    def exists(self, key: str) -> bool: ...
    def etag(self, key: str) -> str: ...
    def delete_prefix(self, prefix: str) -> None: ...
    def check(self) -> None: ...


def _clean(key: str) -> PurePosixPath:
    p = PurePosixPath(key)
    if p.is_absolute() or any(part in ("..", "") for part in p.parts) or "\\" in key:
        raise StorageError(f"invalid storage key {key!r}")
    return p


class LocalStorage:
    """Objects are files under ``root``; keys are relative POSIX paths."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def local_path(self, key: str) -> Path:
        return self.root / _clean(key)

    @contextmanager
    def writer(self, key: str) -> Iterator[BinaryIO]:
        """Stream into a temporary file; it appears under ``key`` only when the block succeeds."""
        target = self.local_path(key)
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(f".{target.name}.{uuid.uuid4().hex}.part")
        fh = open(tmp, "wb")  # noqa: SIM115 - closed on both paths below
        try:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
            fh.close()
            os.replace(tmp, target)
        except BaseException:
            fh.close()
            tmp.unlink(missing_ok=True)
            raise

    def put_file(self, key: str, src: Path) -> None:
        with self.writer(key) as out, open(src, "rb") as fh:
            shutil.copyfileobj(fh, out, 1 << 20)

    def put_bytes(self, key: str, data: bytes) -> None:
        with self.writer(key) as out:
            out.write(data)

    def exists(self, key: str) -> bool:
        return self.local_path(key).is_file()

    def etag(self, key: str) -> str:
        st = self.local_path(key).stat()
        return hashlib.sha256(f"{key}:{st.st_size}:{st.st_mtime_ns}".encode()).hexdigest()[:32]

    def delete_prefix(self, prefix: str) -> None:
        path = self.local_path(prefix)
        if path.is_dir():
            shutil.rmtree(path, ignore_errors=True)
        elif path.exists():
            path.unlink()

    def check(self) -> None:
        probe = self.root / f".probe-{uuid.uuid4().hex}"
        probe.write_bytes(b"ok")
        probe.unlink()


def open_storage(url: str) -> LocalStorage:
    if url.startswith("file://"):
        return LocalStorage(Path(url[len("file://") :]).expanduser())
    raise StorageError(f"unsupported storage URL {url!r}")

"""Object storage behind one interface: a local directory (``file://DIR``) or any S3-compatible store
(``s3://BUCKET/PREFIX``: AWS, MinIO, R2) through fsspec + s3fs, whose endpoint and credentials come from
the standard AWS variables (``AWS_ENDPOINT_URL`` / ``AWS_ENDPOINT_URL_S3``, ``AWS_ACCESS_KEY_ID``,
``AWS_SECRET_ACCESS_KEY``, ``AWS_REGION``).

Writes are atomic: an object appears under its key only when its writer's block succeeds (a temporary
file renamed into place; an S3 multipart upload completed, or aborted on failure), so a reader never
sees half an object. Keys are relative POSIX paths; nothing outside this module sees a local path.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import time
import uuid
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import BinaryIO, Protocol

CHUNK = 1 << 20


class StorageError(Exception):
    """A storage key is invalid or an object is missing."""


class StorageUnavailable(StorageError):
    """The store cannot be reached or refuses the request (down, bad credentials, no bucket)."""


@dataclass(frozen=True)
class ObjectInfo:
    """size: bytes. etag: an opaque validator that changes when the object does."""

    size: int
    etag: str


class Storage(Protocol):
    url: str

    def writer(self, key: str) -> AbstractContextManager[BinaryIO]: ...
    def reader(self, key: str) -> AbstractContextManager[BinaryIO]: ...
    def put_file(self, key: str, src: Path) -> None: ...
    def get_file(self, key: str, dst: Path) -> None: ...
    def put_bytes(self, key: str, data: bytes) -> None: ...
    def exists(self, key: str) -> bool: ...
    def info(self, key: str) -> ObjectInfo: ...
    def delete_prefix(self, prefix: str) -> None: ...
    def children(self, prefix: str) -> list[str]: ...
    def newest_mtime(self, prefix: str) -> float | None: ...
    def sweep_partials(self, max_age_s: float) -> int: ...
    def presigned_url(self, key: str, expires_s: int, filename: str) -> str | None: ...
    def check(self) -> None: ...


def _clean(key: str) -> PurePosixPath:
    p = PurePosixPath(key)
    if not key or p.is_absolute() or ".." in p.parts or "//" in key or "\\" in key:
        raise StorageError(f"invalid storage key {key!r}")
    return p


class _Objects:
    """What every store derives from its own ``writer`` (a subclass defines it)."""

    def put_file(self, key: str, src: Path) -> None:
        with self.writer(key) as out, open(src, "rb") as fh:
            shutil.copyfileobj(fh, out, CHUNK)

    def put_bytes(self, key: str, data: bytes) -> None:
        with self.writer(key) as out:
            out.write(data)


def _files_under(root: Path) -> Iterator[Path]:
    """Every file under ``root``; a folder deleted during the walk (a job's delete) is skipped."""
    for folder, _dirs, files in os.walk(root, onerror=lambda _exc: None):
        for name in files:
            yield Path(folder) / name


class LocalStorage(_Objects):
    """Objects are files under ``root``."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.url = f"file://{self.root}"

    def _path(self, key: str) -> Path:
        return self.root / _clean(key)

    @contextmanager
    def writer(self, key: str) -> Iterator[BinaryIO]:
        """Stream into a temporary file; it appears under ``key`` only when the block succeeds."""
        target = self._path(key)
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

    @contextmanager
    def reader(self, key: str) -> Iterator[BinaryIO]:
        try:
            fh = open(self._path(key), "rb")  # noqa: SIM115 - closed below
        except FileNotFoundError as exc:
            raise StorageError(f"no object {key!r}") from exc
        try:
            yield fh
        finally:
            fh.close()

    def get_file(self, key: str, dst: Path) -> None:
        with self.reader(key) as fh, open(dst, "wb") as out:
            shutil.copyfileobj(fh, out, CHUNK)

    def exists(self, key: str) -> bool:
        return self._path(key).is_file()

    def info(self, key: str) -> ObjectInfo:
        try:
            st = self._path(key).stat()
        except FileNotFoundError as exc:
            raise StorageError(f"no object {key!r}") from exc
        digest = hashlib.sha256(f"{key}:{st.st_size}:{st.st_mtime_ns}".encode()).hexdigest()[:32]
        return ObjectInfo(st.st_size, digest)

    def delete_prefix(self, prefix: str) -> None:
        path = self._path(prefix)
        if path.is_dir():
            shutil.rmtree(path, ignore_errors=True)
        elif path.exists():
            path.unlink()

    def children(self, prefix: str) -> list[str]:
        path = self._path(prefix)
        return sorted(f"{prefix}/{p.name}" for p in path.iterdir()) if path.is_dir() else []

    def newest_mtime(self, prefix: str) -> float | None:
        """The last-modified time (epoch seconds) of the newest object under ``prefix``; None for none."""
        path = self._path(prefix)
        if path.is_file():
            return path.stat().st_mtime
        times = []
        for sub in _files_under(path):
            with contextlib.suppress(FileNotFoundError):  # a writer renaming or a delete under way
                times.append(sub.stat().st_mtime)
        return max(times, default=None)

    def presigned_url(self, key: str, expires_s: int, filename: str) -> str | None:
        return None  # a directory has no URLs of its own; the API streams the file

    def sweep_partials(self, max_age_s: float) -> int:
        """Remove the writers' ``.part`` files that nothing wrote to for ``max_age_s`` (a process
        killed mid-write leaves its file behind); returns how many went."""
        removed, cutoff = 0, time.time() - max_age_s
        for part in _files_under(self.root):
            if not (part.name.startswith(".") and part.name.endswith(".part")):
                continue
            with contextlib.suppress(FileNotFoundError):  # its writer finished or gave up meanwhile
                if part.stat().st_mtime < cutoff:
                    part.unlink()
                    removed += 1
        return removed

    def check(self) -> None:
        probe = self.root / f".probe-{uuid.uuid4().hex}"
        try:
            probe.write_bytes(b"ok")
            probe.unlink()
        except OSError as exc:
            raise StorageUnavailable(f"the storage directory {self.root} is not writable: {exc}") from exc


class S3Storage(_Objects):
    """Objects under ``s3://bucket/prefix``; multipart uploads in ``block_size`` parts, so memory stays
    bounded by one part whatever the object's size."""

    def __init__(self, url: str, *, block_size: int = 8 << 20) -> None:
        import s3fs

        rest = url[len("s3://") :].strip("/")
        bucket, _, prefix = rest.partition("/")
        if not bucket:
            raise StorageError(f"the storage URL {url!r} names no bucket (s3://BUCKET/PREFIX)")
        self.url, self.bucket, self.prefix = url, bucket, prefix.strip("/")
        self.block_size = max(5 << 20, block_size)  # S3's smallest multipart part
        # no listing cache: several processes write the same bucket
        self.fs = s3fs.S3FileSystem(
            use_listings_cache=False,
            skip_instance_cache=True,
            config_kwargs={"connect_timeout": 5, "read_timeout": 60, "retries": {"max_attempts": 3}},
        )

    def _path(self, key: str) -> str:
        clean = _clean(key).as_posix()
        return f"{self.bucket}/{self.prefix}/{clean}" if self.prefix else f"{self.bucket}/{clean}"

    def _fail(self, exc: BaseException, what: str) -> StorageError:
        if isinstance(exc, FileNotFoundError):
            return StorageError(f"no object {what!r}")
        detail = f"{type(exc).__name__}: {exc}"
        return StorageUnavailable(f"the object store {self.url} failed on {what!r}: {detail}")

    @contextmanager
    def writer(self, key: str) -> Iterator[BinaryIO]:
        """A multipart upload past one part; completed when the block succeeds, aborted otherwise."""
        try:
            fh = self.fs.open(self._path(key), "wb", block_size=self.block_size)
        except Exception as exc:
            raise self._fail(exc, key) from exc
        try:
            yield fh
        except BaseException:
            self._discard(fh)
            raise
        try:
            fh.close()
        except Exception as exc:
            self._discard(fh)
            raise self._fail(exc, key) from exc

    @staticmethod
    def _discard(fh) -> None:
        """Abort the multipart upload: nothing appears under the key."""
        with contextlib.suppress(Exception):  # the store may be what failed; S3 expires stale uploads
            fh.discard()
        fh.closed = True

    @contextmanager
    def reader(self, key: str) -> Iterator[BinaryIO]:
        try:
            fh = self.fs.open(self._path(key), "rb", block_size=CHUNK)
        except Exception as exc:
            raise self._fail(exc, key) from exc
        try:
            yield fh
        finally:
            fh.close()

    def get_file(self, key: str, dst: Path) -> None:
        try:
            self.fs.get_file(self._path(key), str(dst))
        except Exception as exc:
            Path(dst).unlink(missing_ok=True)
            raise self._fail(exc, key) from exc

    def exists(self, key: str) -> bool:
        try:
            return bool(self.fs.isfile(self._path(key)))
        except Exception as exc:
            raise self._fail(exc, key) from exc

    def info(self, key: str) -> ObjectInfo:
        try:
            meta = self.fs.info(self._path(key))
        except Exception as exc:
            raise self._fail(exc, key) from exc
        return ObjectInfo(int(meta["size"]), str(meta.get("ETag", "")).strip('"') or str(meta["size"]))

    def delete_prefix(self, prefix: str) -> None:
        path = self._path(prefix)
        try:
            if self.fs.exists(path):
                self.fs.rm(path, recursive=True)
        except FileNotFoundError:
            return
        except Exception as exc:
            raise self._fail(exc, prefix) from exc

    def children(self, prefix: str) -> list[str]:
        try:
            entries = self.fs.ls(self._path(prefix), detail=False)
        except FileNotFoundError:
            return []
        except Exception as exc:
            raise self._fail(exc, prefix) from exc
        return sorted(f"{prefix}/{PurePosixPath(e).name}" for e in entries)

    def newest_mtime(self, prefix: str) -> float | None:
        """The newest ``LastModified`` (epoch seconds) of the objects under ``prefix`` (one listing);
        None for none."""
        try:
            found = self.fs.find(self._path(prefix), detail=True)
        except FileNotFoundError:
            return None
        except Exception as exc:
            raise self._fail(exc, prefix) from exc
        times = []
        for meta in found.values():
            modified = meta.get("LastModified") or meta.get("last_modified")
            if modified is not None and meta.get("type", "file") != "directory":
                times.append(modified.timestamp() if hasattr(modified, "timestamp") else float(modified))
        return max(times, default=None)

    def sweep_partials(self, max_age_s: float) -> int:
        """Nothing to do here: an unfinished multipart upload is the bucket's to abort, by its lifecycle
        rule (docker/README.md; MinIO aborts them itself after a day)."""
        return 0

    def presigned_url(self, key: str, expires_s: int, filename: str) -> str | None:
        try:
            return self.fs.sign(
                self._path(key),
                expiration=expires_s,
                ResponseContentDisposition=f'attachment; filename="{filename}"',
            )
        except Exception as exc:
            raise self._fail(exc, key) from exc

    def check(self) -> None:
        """Write, read and delete a probe object: the bucket exists and the credentials may write."""
        key = f".probe/{uuid.uuid4().hex}"
        try:
            self.put_bytes(key, b"ok")
            with self.reader(key) as fh:
                fh.read()
            self.fs.rm(self._path(key))
        except StorageUnavailable:
            raise
        except Exception as exc:  # a missing bucket reads as a missing object
            raise StorageUnavailable(
                f"the bucket {self.bucket!r} of {self.url} does not exist or cannot be written: {exc}"
            ) from exc


def open_storage(url: str, *, block_size: int = 8 << 20) -> LocalStorage | S3Storage:
    """The store a ``MESHTEX_STORAGE_URL`` names."""
    if url.startswith("file://"):
        return LocalStorage(Path(url[len("file://") :]).expanduser())
    if url.startswith("s3://"):
        return S3Storage(url, block_size=block_size)
    raise StorageError(f"unsupported storage URL {url!r}: use file://DIR or s3://BUCKET/PREFIX")

"""One validated settings object per process, read from ``MESHTEX_*`` environment variables."""

from __future__ import annotations

import hashlib
import json
import logging
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from engine.params import MAX_VARIANTS

if TYPE_CHECKING:
    from engine.meshdata import MeshLimits

log = logging.getLogger("meshtex")


# a list read from one variable: comma-separated ("a,b") or a JSON array; NoDecode keeps
# pydantic-settings from insisting on JSON, the validator below splits
CommaList = Annotated[list[str], NoDecode]


def hash_key(key: str) -> str:
    """How API keys are stored: the hex sha256 of the key."""
    return hashlib.sha256(key.encode()).hexdigest()


class Settings(BaseSettings):
    """Service and worker settings. With no ``redis_url`` the process runs embedded (fakeredis, one
    worker thread): a development mode, where no API key is also allowed."""

    model_config = SettingsConfigDict(env_prefix="MESHTEX_", extra="ignore")

    redis_url: str | None = None
    storage_url: str = "file://./data"
    # S3 stores: objects upload in parts of this size (memory per upload stays one part); artifacts are
    # served by the API, or with artifact_redirect by a 307 to a presigned URL valid presign_expiry_s
    storage_part_bytes: int = Field(8 * 1024 * 1024, ge=5 * 1024 * 1024)
    artifact_redirect: bool = False
    presign_expiry_s: int = Field(300, ge=1, le=7 * 24 * 3600)
    # how often the API removes stored objects of jobs whose record is gone (deleted or expired)
    sweep_interval_s: float = Field(600.0, gt=0)
    # the sweeper removes only objects whose newest file is older than this: a Redis that lost its data
    # (a FLUSHALL, a restart without persistence) makes every job look unowned, and the margin leaves
    # time to notice and restore it before any object goes (the records expire after job_ttl_s anyway)
    sweep_min_age_s: float = Field(3 * 24 * 3600.0, ge=0)
    # a job that meets an unavailable store goes back to the queue after this many seconds x attempt
    storage_retry_s: float = Field(10.0, ge=0)
    # "name=sha256hex" entries (``meshtex hash-key KEY`` prints the hash); admin keys see every job
    api_keys: CommaList = []
    admin_keys: CommaList = []
    allow_insecure: bool = False
    max_upload_bytes: int = Field(100 * 1024 * 1024, ge=1024)
    max_faces: int = Field(500_000, ge=1)
    # seconds a worker's UV unwrap may take: xatlas within it, else a projection atlas (dense scans)
    uv_budget_s: float = Field(60.0, gt=0)
    # one decoded texture or mask at most (8192 x 8192); Pillow's own bomb limit is set to the same
    max_image_pixels: int = Field(64 * 1024 * 1024, ge=64 * 64)
    # all the decoded textures of one mesh together (each distinct image counts once)
    max_total_image_pixels: int = Field(256 * 1024 * 1024, ge=64 * 64)
    # glTF primitives placed by all nodes together: each placement is a copy in the flattened mesh
    max_placements: int = Field(20_000, ge=1)
    # entries of each top-level glTF array (nodes, meshes, accessors, bufferViews, materials, images,
    # ...), counted on the plain JSON before the document is built
    max_gltf_entries: int = Field(10_000, ge=1)
    # materials of a mesh (OBJ usemtl slots, glTF materials): each is baked into a texture of its own
    max_materials: int = Field(256, ge=1)
    # seconds a connection may take to send its request's headers, and an upload may go without a
    # byte, before it is closed (408 upload_stalled): a client that holds them open holds memory
    header_timeout_s: float = Field(10.0, gt=0)
    body_idle_s: float = Field(30.0, gt=0)
    keep_alive_s: float = Field(5.0, gt=0)
    # the API reads each upload in full in a child process with these limits: memory (a size) above
    # the child's start, CPU seconds and wall-clock seconds; a file past them is refused with a code
    validation_memory: str = "2GiB"
    validation_cpu_s: int = Field(60, ge=1)
    validation_timeout_s: float = Field(90.0, gt=0)
    # uploads read at once by one API process, in all and per key (past them: 503 / 429, Retry-After)
    max_validations: int = Field(4, ge=1)
    max_validations_per_key: int = Field(2, ge=1)
    max_active_jobs_per_key: int = Field(4, ge=1)
    active_jobs_retry_after_s: int = Field(30, ge=1)  # the Retry-After past it: about a job's length
    # uploads whose bodies one API process reads at once, per key and per client address (429
    # too_many_uploads): a client cannot hold the spool and the store open with many slow bodies
    max_uploads_per_key: int = Field(4, ge=1)
    max_uploads_per_address: int = Field(8, ge=1)
    # what one key may keep: job records (within job_ttl_s) and bytes in the store (inputs and
    # outputs of its jobs still kept); past either, 429 quota_exceeded until jobs are deleted or expire
    max_records_per_key: int = Field(10_000, ge=1)
    max_stored_bytes_per_key: int = Field(20 * 2**30, ge=1)
    # looks (the prompt and its variants) one texture job may ask for
    max_variants: int = Field(8, ge=1, le=MAX_VARIANTS)
    rate_limit_per_minute: int = Field(60, ge=1)
    default_model: str = "auto"
    # embedded mode: its in-process Redis saved under the file store (<data>/.embedded/redis.json)
    # every this many seconds and at shutdown, and read back at start, so jobs outlive a restart
    embedded_state: bool = True
    embedded_state_s: float = Field(5.0, gt=0)
    # a job naming a model no live worker runs is refused at submit (422 model_unavailable) unless this
    # is set: then it waits in the queue for a worker that has it
    accept_unserved_models: bool = False
    # the quality preset of jobs that name none: auto = draft where the worker runs ``tiny`` (a CPU
    # host without the real weights, so that a first job ends in seconds), standard elsewhere
    default_quality: Literal["auto", "draft", "standard", "high"] = "auto"
    model_path: str | None = None
    t2i_model_path: str | None = None
    device: str = "auto"
    # the peak a job may take the worker's memory on its device to, the resident model included: bytes
    # or a size ("12GiB", "8G"); auto: 11 GiB on CUDA (standard at 8 or 16 views stays under 12 GiB),
    # 3 GiB on the CPU. Batched work over views is chunked to fit it (view_chunk auto)
    memory_budget: str = "auto"
    # CUDA workers use deterministic kernels (same inputs and seed, same texture); off trades that for speed
    deterministic: bool = True
    job_ttl_s: int = Field(7 * 24 * 3600, ge=60)
    job_timeout_s: int = Field(3600, ge=1)
    max_attempts: int = Field(3, ge=1, le=10)
    worker_heartbeat_s: float = Field(5.0, gt=0)
    worker_ttl_s: float = Field(20.0, gt=0)
    # the reaper requeues a running job only when its worker's key is gone AND the job's own heartbeat_at
    # is older than this: a Redis outage longer than worker_ttl_s (which expires every worker key) but
    # shorter than this never sends a job that is still running back to the queue
    reap_stale_s: float = Field(120.0, gt=0)
    shutdown_grace_s: float = Field(30.0, ge=0)
    # a hook for tests: while this file exists, a running job waits at its next cancel check in a stage
    # the file names (comma-separated; an empty file: any stage); a cancel, a delete, a shutdown and the
    # time limit still act at once. Tests hold a job at a known point with it instead of giving it
    # hundreds of steps.
    hold_file: str = ""
    events_max_len: int = Field(2000, ge=10)
    sse_ping_s: float = Field(15.0, gt=0)
    # an event stream ends after this long; clients reconnect with Last-Event-ID (EventSource does), so a
    # stream never outlives a proxy's timeout or holds its slot forever
    sse_max_s: float = Field(600.0, gt=0)
    max_event_streams: int = Field(1000, ge=1)
    max_event_streams_per_key: int = Field(100, ge=1)
    # Standard Webhooks signing secrets (whsec_<base64>): one per API key owner ("name=whsec_..."
    # entries), else the default webhook_secret; deliveries are signed with their job owner's
    webhook_secret: str | None = None
    webhook_secrets: CommaList = []
    webhook_max_response_bytes: int = Field(64 * 1024, ge=0)
    webhook_deadline_s: float = Field(10.0, gt=0)
    webhook_allow_hosts: CommaList = []
    webhook_max_attempts: int = Field(6, ge=1)
    # deliveries in flight at once to one destination host (host:port), per worker: a slow receiver
    # holds at most this many of the sender's threads, and other hosts' deliveries go on meanwhile
    webhook_host_concurrency: int = Field(2, ge=1, le=64)
    cors_origins: CommaList = []
    # /metrics answers only requests with a valid API key (off by default: it shows aggregate counts
    # only, costs a fixed few Redis reads, and Prometheus scrapers seldom carry a bearer key)
    metrics_require_key: bool = False
    # /readyz answers from its last result for this long: its checks (a storage probe object on S3)
    # run at most once per window, however often it is asked
    ready_cache_s: float = Field(5.0, ge=0)
    queue_name: str = "meshtex"
    # the preparation queue (MESHTEX_PREP_QUEUE_NAME): a texture job's CPU step (load, validate, UVs) runs
    # there, on `meshtex worker --queues prep` hosts, and hands the job on to queue_name for the model
    # step. Unset: one step on queue_name, as a single host runs it. Set it on the API and every
    # worker together. The embedded `meshtex serve` sets it for its own two threads.
    prep_queue_name: str | None = Field(None, min_length=1, pattern=r"^[A-Za-z0-9_.:-]+$")
    # a model worker whose own queue is empty takes preparation work (so one host alone loses nothing)
    gpu_prepares_when_idle: bool = False
    key_prefix: str = "meshtex"

    @field_validator(
        "api_keys", "admin_keys", "webhook_secrets", "webhook_allow_hosts", "cors_origins", mode="before"
    )
    @classmethod
    def _split(cls, value: object) -> object:
        if isinstance(value, str):
            text = value.strip()
            items = json.loads(text) if text.startswith("[") else text.split(",")
        elif isinstance(value, list | tuple):
            items = list(value)
        else:
            return value
        return [str(item).strip() for item in items if str(item).strip()]

    @field_validator("api_keys", "admin_keys")
    @classmethod
    def _key_entries(cls, entries: list[str]) -> list[str]:
        for item in entries:
            name, sep, digest = item.partition("=")
            if not sep or not name.strip() or len(digest.strip()) != 64:
                raise ValueError(f"API key entries look like name=<sha256 hex>, got {item[:20]!r}")
        return entries

    @field_validator("webhook_secrets")
    @classmethod
    def _secret_entries(cls, entries: list[str]) -> list[str]:
        for item in entries:
            if "=" not in item:
                raise ValueError(f"webhook_secrets entries look like name=whsec_..., got {item[:12]!r}")
        return entries

    @field_validator("memory_budget", "validation_memory", mode="before")
    @classmethod
    def _memory(cls, value: object, info) -> str:
        from engine.params import parse_memory

        text = str(value).strip()
        parsed = parse_memory(text, f"MESHTEX_{info.field_name.upper()}")  # a bad size stops the start
        if info.field_name == "validation_memory" and parsed is None:
            raise ValueError("MESHTEX_VALIDATION_MEMORY must be a size such as 2GiB, not auto")
        return text

    def mesh_limits(self, *, textures: bool = True) -> MeshLimits:
        """The input limits of a mesh upload. A bundle unpacks to at most the upload limit: what is
        parsed is never larger than a plain upload could be, and a zip bomb stops there."""
        from engine.meshdata import MeshLimits

        return MeshLimits(
            max_bytes=self.max_upload_bytes,
            max_faces=self.max_faces,
            max_bundle_bytes=self.max_upload_bytes,
            max_image_pixels=self.max_image_pixels,
            max_total_image_pixels=self.max_total_image_pixels,
            max_placements=self.max_placements,
            max_gltf_entries=self.max_gltf_entries,
            max_materials=self.max_materials,
            textures=textures,
            side_files=False,
        )

    @property
    def validation_memory_bytes(self) -> int:
        from engine.params import parse_memory

        return int(parse_memory(self.validation_memory, "MESHTEX_VALIDATION_MEMORY") or 0)

    @field_validator("redis_url")
    @classmethod
    def _redis(cls, value: str | None) -> str | None:
        if value is None:
            return None
        if not value.strip():
            raise ValueError(
                "MESHTEX_REDIS_URL is set but empty: unset it for the embedded mode, or give a URL"
            )
        if not value.startswith(("redis://", "rediss://", "unix://")):
            raise ValueError(f"MESHTEX_REDIS_URL must be redis://, rediss:// or unix://, got {value[:40]!r}")
        return value

    @field_validator("storage_url")
    @classmethod
    def _storage(cls, value: str) -> str:
        if value.startswith("file://") and len(value) > len("file://"):
            return value
        if value.startswith("s3://") and value[len("s3://") :].strip("/"):
            return value
        raise ValueError("storage_url must be file://DIR or s3://BUCKET[/PREFIX]")

    @property
    def embedded(self) -> bool:
        return not self.redis_url

    @property
    def storage_root(self) -> Path:
        """The directory of a file:// store."""
        if not self.storage_url.startswith("file://"):
            raise ValueError(f"storage_url {self.storage_url!r} is not a directory")
        return Path(self.storage_url[len("file://") :]).expanduser().resolve()

    @staticmethod
    def _entries(entries: list[str]) -> dict[str, str]:
        """``name=value`` entries as {value: name}."""
        out: dict[str, str] = {}
        for item in entries:
            name, _, value = item.partition("=")
            out[value.strip().lower()] = name.strip()
        return out

    @property
    def key_table(self) -> dict[str, tuple[str, bool]]:
        """sha256 -> (owner name, is admin)."""
        table = {h: (n, False) for h, n in self._entries(self.api_keys).items()}
        table.update({h: (n, True) for h, n in self._entries(self.admin_keys).items()})
        return table

    @property
    def auth_enabled(self) -> bool:
        return bool(self.key_table)

    @property
    def cors_list(self) -> list[str]:
        return list(self.cors_origins)

    @property
    def webhook_secret_table(self) -> dict[str, str]:
        """API key owner -> its webhook signing secret."""
        return {
            name.strip(): secret.strip()
            for name, _, secret in (item.partition("=") for item in self.webhook_secrets)
        }

    def secret_for(self, owner: str | None) -> str | None:
        return self.webhook_secret_table.get(owner or "", self.webhook_secret)

    @model_validator(mode="after")
    def _queues(self) -> Settings:
        if self.prep_queue_name is not None and self.prep_queue_name == self.queue_name:
            raise ValueError(
                f"MESHTEX_PREP_QUEUE_NAME must differ from MESHTEX_QUEUE_NAME ({self.queue_name!r}): the "
                "preparation queue is a queue of its own"
            )
        return self

    @model_validator(mode="after")
    def _secrets(self) -> Settings:
        from service.domain.webhooks import check_secret

        if self.webhook_secret is not None:
            check_secret(self.webhook_secret, "MESHTEX_WEBHOOK_SECRET")
        for name, secret in self.webhook_secret_table.items():
            check_secret(secret, f"the webhook secret of {name!r} (MESHTEX_WEBHOOK_SECRETS)")
        return self

    @property
    def webhook_hosts(self) -> set[str]:
        return {h.lower() for h in self.webhook_allow_hosts}

    def check_safety(self) -> None:
        """Refuse to serve HTTP openly with a real Redis; shout about unsafe development settings. (The
        entries themselves are checked when the settings are made; this is the API's policy, which
        a worker, serving nothing, does not apply.)"""
        if not self.auth_enabled:
            if not self.embedded and not self.allow_insecure:
                raise ValueError(
                    "no API keys configured (MESHTEX_API_KEYS) with a real Redis: set keys, or "
                    "MESHTEX_ALLOW_INSECURE=1 to run an open server on purpose"
                )
            log.warning("!!! meshtex runs WITHOUT API keys: anyone who reaches this port can submit jobs !!!")
        if self.embedded:
            log.warning(
                "!!! meshtex runs EMBEDDED (in-process fake Redis, a preparation and a model thread): "
                "dev mode only !!!"
            )


@lru_cache
def get_settings() -> Settings:
    return Settings()

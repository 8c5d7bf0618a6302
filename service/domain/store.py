"""The project's own job records (a Redis hash per job), their indexes and event streams.

RQ only executes; the record is the source of truth. Status changes go through one Lua script so that
two processes (a worker finishing, an API cancelling, a reaper requeueing) never both win.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import threading
import time
import uuid
from collections.abc import AsyncIterator, Iterable

TERMINAL = ("succeeded", "failed", "canceled")
JSON_FIELDS = (
    "params",
    "progress",
    "error",
    "artifacts",
    "metrics",
    "webhook_events",
    "warnings",
    "reference_keys",
)

_TRANSITION = """
-- KEYS: job, counts, running set, queued set. ARGV: allowed statuses (JSON), new status, the worker that
-- must own the job ('' for none), the active-set key prefix, the by-status index prefix, a guard field
-- and the value it must hold ('' for none), then field/value pairs. The status, its counts and every
-- index set change together, or nothing does.
local cur = redis.call('HGET', KEYS[1], 'status')
if not cur then return -1 end
local allowed = cjson.decode(ARGV[1])
local ok = false
for _, s in ipairs(allowed) do if s == cur then ok = true end end
if not ok then return 0 end
if ARGV[3] ~= '' and redis.call('HGET', KEYS[1], 'worker') ~= ARGV[3] then return -2 end
if ARGV[6] ~= '' and redis.call('HGET', KEYS[1], ARGV[6]) ~= ARGV[7] then return -3 end
for i = 8, #ARGV, 2 do redis.call('HSET', KEYS[1], ARGV[i], ARGV[i + 1]) end
local status = ARGV[2]
local id = string.match(KEYS[1], '[^:]+$')
local owner = redis.call('HGET', KEYS[1], 'owner') or ''
local created = tonumber(redis.call('HGET', KEYS[1], 'created_at') or '0')
redis.call('ZREM', ARGV[5] .. owner .. ':' .. cur, id)
redis.call('ZREM', ARGV[5] .. '*all*:' .. cur, id)
redis.call('ZADD', ARGV[5] .. owner .. ':' .. status, created, id)
redis.call('ZADD', ARGV[5] .. '*all*:' .. status, created, id)
redis.call('HSET', KEYS[1], 'status', status)
redis.call('HINCRBY', KEYS[2], cur, -1)
redis.call('HINCRBY', KEYS[2], status, 1)
if status == 'running' then redis.call('SADD', KEYS[3], id) else redis.call('SREM', KEYS[3], id) end
if status == 'queued' then redis.call('SADD', KEYS[4], id) else redis.call('SREM', KEYS[4], id) end
if status == 'succeeded' or status == 'failed' or status == 'canceled' then
  redis.call('SREM', ARGV[4] .. owner, id)
end
return 1
"""


_UPDATE = """
if redis.call('EXISTS', KEYS[1]) == 0 then return 0 end
for i = 1, #ARGV, 2 do redis.call('HSET', KEYS[1], ARGV[i], ARGV[i + 1]) end
return 1
"""

_DELETE = """
-- KEYS: job, events, owner index, all index, counts, active set, running set, queued set.
-- ARGV: job id, the by-status index prefix, owner. The status is read and its count and index entries
-- removed in the same script as the record, so a job that finishes as it is deleted cannot skew them.
local cur = redis.call('HGET', KEYS[1], 'status')
if cur then
  redis.call('HINCRBY', KEYS[5], cur, -1)
  redis.call('ZREM', ARGV[2] .. ARGV[3] .. ':' .. cur, ARGV[1])
  redis.call('ZREM', ARGV[2] .. '*all*:' .. cur, ARGV[1])
end
redis.call('DEL', KEYS[1], KEYS[2])
redis.call('ZREM', KEYS[3], ARGV[1])
redis.call('ZREM', KEYS[4], ARGV[1])
redis.call('SREM', KEYS[6], ARGV[1])
redis.call('SREM', KEYS[7], ARGV[1])
redis.call('SREM', KEYS[8], ARGV[1])
if cur then return 1 end
return 0
"""

_ADD_EVENT = """
-- KEYS: job, events. ARGV: max length, ttl, type, data. Appends only while the record exists, so an
-- event written after a delete never recreates the stream.
if redis.call('EXISTS', KEYS[1]) == 0 then return false end
local id = redis.call('XADD', KEYS[2], 'MAXLEN', ARGV[1], '*', 'type', ARGV[3], 'data', ARGV[4])
redis.call('EXPIRE', KEYS[2], ARGV[2])
return id
"""

_BEAT = """
-- KEYS: worker key, live-worker sorted set, the current job's record (or none). ARGV: worker name,
-- info JSON, ttl seconds, now. The worker's key, its place in the set (score: this beat) and its
-- job's heartbeat_at (only while the job is still this worker's and running) change together.
redis.call('SET', KEYS[1], ARGV[2], 'EX', ARGV[3])
redis.call('ZADD', KEYS[2], ARGV[4], ARGV[1])
if KEYS[3] and redis.call('HGET', KEYS[3], 'worker') == ARGV[1]
   and redis.call('HGET', KEYS[3], 'status') == 'running' then
  redis.call('HSET', KEYS[3], 'heartbeat_at', ARGV[4])
end
return 1
"""

_READ_WITH_POSITION = """
local rec = redis.call('HGETALL', KEYS[1])
-- KEYS: job, the main queue's list, the preparation queue's list (or the main one again). ARGV: the
-- preparation queue's name. A record waits in the queue its 'queue' field names.
local pos = false
if redis.call('HGET', KEYS[1], 'status') == 'queued' then
  local rid = redis.call('HGET', KEYS[1], 'rq_id')
  local key = KEYS[2]
  if ARGV[1] ~= '' and redis.call('HGET', KEYS[1], 'queue') == ARGV[1] then key = KEYS[3] end
  if rid then pos = redis.call('LPOS', key, rid) end
end
return {rec, pos}
"""


def webhook_keys(prefix: str) -> tuple[str, str]:
    """The webhook deliveries waiting to be sent (a list) and those waiting to be retried (a sorted set
    by due time); shared by every API and worker process with the same key prefix."""
    return f"{prefix}:webhooks", f"{prefix}:webhooks:retry"


def webhook_route_keys(prefix: str) -> tuple[str, str, str]:
    """The senders' routing keys: the set of destination hosts with deliveries waiting, the prefix of
    each host's own list (``<prefix><host:port>``), and the hash of each job's latest progress
    delivery (job id -> delivery: a newer one replaces the one waiting)."""
    return f"{prefix}:webhooks:hosts", f"{prefix}:webhooks:host:", f"{prefix}:webhooks:progress"


def now() -> float:
    return time.time()


def new_job_id() -> str:
    return str(uuid.uuid4())


class Bell:
    """Wakes the event streams of a job in this process when something is written to it: the embedded
    mode's in-process Redis cannot block a reader, so its streams wait on this instead of polling
    (a real Redis's streams block in XREAD and never wait here). Thread-safe: workers ring it."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._waiters: dict[str, set[tuple[asyncio.AbstractEventLoop, asyncio.Event]]] = {}

    def waiting(self) -> int:
        """How many streams wait now."""
        with self._lock:
            return sum(len(w) for w in self._waiters.values())

    def ring(self, job_id: str) -> None:
        with self._lock:
            waiters = list(self._waiters.get(job_id, ()))
        for loop, event in waiters:
            with contextlib.suppress(RuntimeError):  # its loop has closed
                loop.call_soon_threadsafe(event.set)

    @contextlib.asynccontextmanager
    async def listening(self, job_id: str) -> AsyncIterator[asyncio.Event]:
        """An event set by the next :meth:`ring` of ``job_id`` after entering (register, then read:
        nothing written in between is missed)."""
        entry = (asyncio.get_running_loop(), asyncio.Event())
        with self._lock:
            self._waiters.setdefault(job_id, set()).add(entry)
        try:
            yield entry[1]
        finally:
            with self._lock:
                left = self._waiters.get(job_id)
                if left is not None:
                    left.discard(entry)
                    if not left:
                        del self._waiters[job_id]


BELL = Bell()


class JobStore:
    """Job records, owner indexes, event streams, idempotency and rate-limit keys in Redis."""

    def __init__(
        self, redis, *, prefix: str = "meshtex", ttl_s: int = 7 * 24 * 3600, events_max_len: int = 2000
    ):
        self.r = redis
        self.p = prefix
        self.ttl = ttl_s
        self.max_events = events_max_len
        self._transition = redis.register_script(_TRANSITION)
        self._aread = None
        self._update = redis.register_script(_UPDATE)
        self._delete = redis.register_script(_DELETE)
        self._add_event = redis.register_script(_ADD_EVENT)
        self._beat = redis.register_script(_BEAT)

    # keys
    def k_job(self, job_id: str) -> str:
        return f"{self.p}:job:{job_id}"

    def k_events(self, job_id: str) -> str:
        return f"{self.p}:events:{job_id}"

    def k_owner(self, owner: str) -> str:
        return f"{self.p}:jobs:{owner}"

    @property
    def k_all(self) -> str:
        return f"{self.p}:jobs:*all*"

    def k_by_status(self, owner: str | None, status: str) -> str:
        """Jobs of ``status`` (of ``owner``, or of everyone), scored by creation time: a filtered list
        reads one page of this, however many jobs have other statuses."""
        return f"{self.p}:jobs-by-status:{'*all*' if owner is None else owner}:{status}"

    @property
    def k_counts(self) -> str:
        return f"{self.p}:status_counts"

    @property
    def k_queued(self) -> str:
        return f"{self.p}:queued"

    @property
    def k_running(self) -> str:
        return f"{self.p}:running"

    def k_active(self, owner: str) -> str:
        return f"{self.p}:active:{owner}"

    def k_worker(self, name: str) -> str:
        return f"{self.p}:worker:{name}"

    @property
    def k_workers(self) -> str:
        """Sorted set: worker name -> time of its last beat (what live_workers reads; no SCAN)."""
        return f"{self.p}:workers"

    def k_upload(self, job_id: str) -> str:
        return f"{self.p}:upload:{job_id}"

    def mark_upload(self, job_id: str, ttl_s: int = 6 * 3600) -> None:
        """An upload for ``job_id`` is being received: its objects are not orphans yet."""
        self.r.set(self.k_upload(job_id), "1", ex=ttl_s)

    def unmark_upload(self, job_id: str) -> None:
        self.r.delete(self.k_upload(job_id))

    def owns_objects(self, job_id: str) -> bool:
        """Whether a record or an upload in flight still owns the job's stored objects."""
        return bool(self.r.exists(self.k_job(job_id), self.k_upload(job_id)))

    def record_stage(self, stage: str, seconds: float) -> None:
        """Add one finished engine stage to the totals that /metrics shows."""
        pipe = self.r.pipeline(transaction=False)
        pipe.hincrbyfloat(f"{self.p}:stage_seconds", stage, seconds)
        pipe.hincrby(f"{self.p}:stage_runs", stage, 1)
        pipe.execute()

    def stage_totals(self) -> tuple[dict[str, float], dict[str, int]]:
        """(seconds, runs) per engine stage, over all workers."""
        seconds = self.r.hgetall(f"{self.p}:stage_seconds")
        runs = self.r.hgetall(f"{self.p}:stage_runs")
        return (
            {k.decode(): float(v) for k, v in seconds.items()},
            {k.decode(): int(v) for k, v in runs.items()},
        )

    def claim_once(self, what: str, ttl_s: int = 300) -> bool:
        """True for the first process to claim ``what`` (a reap or an orphan requeue) within ``ttl_s``."""
        return bool(self.r.set(f"{self.p}:once:{what}", "1", nx=True, ex=ttl_s))

    def stage_rates(self, model: str) -> dict[str, float]:
        """The seconds per unit of work that the workers measured for ``model`` (empty until then)."""
        raw = self.r.hgetall(self.k_stage_rates(model))
        return {(k.decode() if isinstance(k, bytes) else k): float(v) for k, v in raw.items()}

    def k_stage_rates(self, model: str) -> str:
        """Hash: stage -> measured seconds per unit of work for a model (for ETAs)."""
        return f"{self.p}:stage_rates:{model}"

    # records
    def create(self, job: dict) -> None:
        record = {k: (json.dumps(v) if k in JSON_FIELDS else v) for k, v in job.items() if v is not None}
        score = float(job["created_at"])
        pipe = self.r.pipeline()
        pipe.hset(self.k_job(job["id"]), mapping=record)
        pipe.expire(self.k_job(job["id"]), self.ttl)
        pipe.zadd(self.k_owner(job["owner"]), {job["id"]: score})
        pipe.zadd(self.k_all, {job["id"]: score})
        pipe.zadd(self.k_by_status(job["owner"], job["status"]), {job["id"]: score})
        pipe.zadd(self.k_by_status(None, job["status"]), {job["id"]: score})
        pipe.sadd(self.k_active(job["owner"]), job["id"])
        pipe.hincrby(self.k_counts, job["status"], 1)
        if job["status"] == "queued":
            pipe.sadd(self.k_queued, job["id"])
        pipe.execute()

    def get(self, job_id: str) -> dict | None:
        return self.decode(self.r.hgetall(self.k_job(job_id)))

    async def aget(self, aredis, job_id: str) -> dict | None:
        """The same read through an asyncio Redis client."""
        return self.decode(await aredis.hgetall(self.k_job(job_id)))

    async def aget_with_position(
        self, aredis, job_id: str, queue_key: str, prep: tuple[str, str] | None = None
    ) -> tuple[dict | None, int | None]:
        """The record and, while queued, its position in the queue it waits in: one round trip (a Lua
        script). ``queue_key``: the main queue's RQ list; ``prep``: (name, RQ list) of the preparation
        queue, when there is one."""
        if self._aread is None:
            self._aread = aredis.register_script(_READ_WITH_POSITION)
        name, key = prep or ("", queue_key)
        flat, pos = await self._aread(keys=[self.k_job(job_id), queue_key, key], args=[name])
        raw = dict(zip(flat[::2], flat[1::2]))
        return self.decode(raw), (None if pos is None or pos is False else int(pos))

    @staticmethod
    def decode(raw: dict) -> dict | None:
        if not raw:
            return None
        rec = {_s(k): _s(v) for k, v in raw.items()}
        for key in JSON_FIELDS:
            if key in rec:
                rec[key] = json.loads(rec[key])
        for key in ("created_at", "started_at", "finished_at", "heartbeat_at", "prep_seconds"):
            if key in rec:
                rec[key] = float(rec[key])
        rec["attempts"] = int(rec.get("attempts", 0))
        if "prep_attempts" in rec:
            rec["prep_attempts"] = int(rec["prep_attempts"])
        return rec

    def update(self, job_id: str, **fields) -> bool:
        """Set fields of an existing record (never recreates a deleted one); False when it is gone."""
        args = []
        for k, v in fields.items():
            if v is not None:
                args += [k, json.dumps(v) if k in JSON_FIELDS else str(v)]
        return bool(args) and self._update(keys=[self.k_job(job_id)], args=args) == 1

    def transition(
        self,
        job_id: str,
        allowed: Iterable[str],
        status: str,
        *,
        owner_worker: str | None = None,
        guard: tuple[str, str] | None = None,
        **fields,
    ) -> bool:
        """Set ``status`` (and fields) only if the current status is in ``allowed``, with
        ``owner_worker`` only while the job is that worker's, and with ``guard`` (field, value) only while
        that field holds that value; the counts and index sets change in the same script."""
        by_status = self.k_by_status("", "")[:-1]  # "<prefix>:jobs-by-status:" + owner + ":" + status
        args = [json.dumps(list(allowed)), status, owner_worker or "", self.k_active(""), by_status]
        args += list(guard) if guard else ["", ""]
        for k, v in fields.items():
            if v is not None:
                args += [k, json.dumps(v) if k in JSON_FIELDS else str(v)]
        keys = [self.k_job(job_id), self.k_counts, self.k_running, self.k_queued]
        changed = self._transition(keys=keys, args=args) == 1
        BELL.ring(job_id)
        return changed

    def k_usage(self, owner: str) -> str:
        """Hash: job id -> "created_at bytes", what each kept job of ``owner`` holds in the store."""
        return f"{self.p}:usage:{owner}"

    def add_usage(self, owner: str, job_id: str, created_at: float, nbytes: int) -> None:
        """Count ``nbytes`` more in the store for ``owner``'s job (its input, then its outputs)."""
        key = self.k_usage(owner)
        held = _s(self.r.hget(key, job_id) or f"{created_at!r} 0").split()
        self.r.hset(key, job_id, f"{held[0]} {int(held[1]) + int(nbytes)}")
        self.r.expire(key, self.ttl)

    def drop_usage(self, owner: str, job_id: str, nbytes: int | None = None) -> None:
        """The job holds ``nbytes`` fewer bytes (None: all of them; its objects were deleted)."""
        key = self.k_usage(owner)
        if nbytes is None:
            self.r.hdel(key, job_id)
            return
        held = _s(self.r.hget(key, job_id) or "")
        if held:
            created, count = held.split()
            self.r.hset(key, job_id, f"{created} {max(0, int(count) - int(nbytes))}")

    def usage(self, owner: str) -> tuple[int, int]:
        """(records, bytes in the store) that ``owner``'s kept jobs hold: records created within the
        record lifetime; entries of expired jobs are dropped as they are met."""
        horizon = now() - self.ttl
        records = int(self.r.zcount(self.k_owner(owner), horizon, "+inf"))
        key, total, gone = self.k_usage(owner), 0, []
        for job_id, value in self.r.hgetall(key).items():
            created, count = _s(value).split()
            if float(created) < horizon:
                gone.append(job_id)
            else:
                total += int(count)
        if gone:
            self.r.hdel(key, *gone)
        return records, total

    def delete(self, job_id: str, owner: str) -> None:
        """Remove the record, its events and its index entries in one script (the status it had is
        read there too, so the counts never drift)."""
        by_status = self.k_by_status("", "")[:-1]
        keys = [
            self.k_job(job_id),
            self.k_events(job_id),
            self.k_owner(owner),
            self.k_all,
            self.k_counts,
            self.k_active(owner),
            self.k_running,
            self.k_queued,
        ]
        self._delete(keys=keys, args=[job_id, by_status, owner])
        BELL.ring(job_id)

    def list(
        self, owner: str | None, *, status: str | None = None, cursor: str | None = None, limit: int = 20
    ):
        """Newest first. ``cursor`` is the opaque value returned as ``next_cursor``. A status filter reads
        that status's own index, and each page's records come in one round trip, so a page costs O(page)
        Redis calls; index entries whose record expired are pruned as they are met."""
        key = self.k_all if owner is None else self.k_owner(owner)
        if status:
            key = self.k_by_status(owner, status)
        max_score = "+inf"
        after: tuple[float, str] | None = None
        if cursor:
            score_text, _, last_id = cursor.partition(":")
            max_score = score_text
            after = (float(score_text), last_id)
        items: list[dict] = []
        start = 0
        batch = limit + 1
        while len(items) < limit:
            ids = self.r.zrevrangebyscore(key, max_score, "-inf", start=start, num=batch, withscores=True)
            if not ids:
                break
            start += len(ids)
            # equal scores come in descending member order: skip up to and including the cursor's
            wanted = [
                _s(raw_id)
                for raw_id, score in ids
                if not (after is not None and score == after[0] and _s(raw_id) >= after[1])
            ]
            pipe = self.r.pipeline(transaction=False)
            for jid in wanted:
                pipe.hgetall(self.k_job(jid))
            gone = []
            for jid, raw in zip(wanted, pipe.execute()):
                rec = self.decode(raw)
                if rec is None:
                    gone.append(jid)
                    continue
                if status and rec["status"] != status:
                    continue
                items.append(rec)
                if len(items) == limit:
                    break
            if gone:  # expired records: drop their index entries so later pages skip them for free
                self.r.zrem(key, *gone)
                start -= len(gone)
            batch = max(batch * 2, 50)
        next_cursor = None
        if len(items) == limit:
            last = items[-1]
            next_cursor = f"{last['created_at']!r}:{last['id']}"
        return items, next_cursor

    def status_counts(self) -> dict[str, int]:
        return {_s(k): int(v) for k, v in self.r.hgetall(self.k_counts).items()}

    def active_count(self, owner: str) -> int:
        """Queued or running jobs of an owner; members whose record expired are pruned."""
        members = [_s(m) for m in self.r.smembers(self.k_active(owner))]
        if not members:
            return 0
        pipe = self.r.pipeline()
        for m in members:
            pipe.exists(self.k_job(m))
        gone = [m for m, alive in zip(members, pipe.execute()) if not alive]
        if gone:
            self.r.srem(self.k_active(owner), *gone)
        return len(members) - len(gone)

    def running_ids(self) -> list[str]:
        return [_s(x) for x in self.r.smembers(self.k_running)]

    def queued_ids(self) -> list[str]:
        return [_s(x) for x in self.r.smembers(self.k_queued)]

    # events
    def add_event(self, job_id: str, kind: str, data: dict) -> str | None:
        """Append to the job's stream (capped, with the record's TTL); None when the record is gone,
        so a late writer never recreates a deleted job's stream."""
        keys = [self.k_job(job_id), self.k_events(job_id)]
        event_id = self._add_event(keys=keys, args=[self.max_events, self.ttl, kind, json.dumps(data)])
        BELL.ring(job_id)
        return None if event_id is None else _s(event_id)

    def read_events(self, job_id: str, after: str = "0-0", block_ms: int | None = None, count: int = 100):
        """[(event id, type, data)] after ``after``; blocks up to ``block_ms`` when there are none."""
        res = self.r.xread({self.k_events(job_id): after}, count=count, block=block_ms)
        out = []
        for _stream, entries in res or []:
            for eid, fields in entries:
                f = {_s(k): _s(v) for k, v in fields.items()}
                out.append((_s(eid), f["type"], json.loads(f["data"])))
        return out

    # limits
    def hit_rate(self, owner: str, limit: int) -> int | None:
        """Count one request; None when under ``limit`` this minute, else seconds until the next one."""
        window = int(now() // 60)
        key = f"{self.p}:rate:{owner}:{window}"
        count = self.r.incr(key)
        if count == 1:
            self.r.expire(key, 61)
        if count > limit:
            return max(1, 60 - int(now() % 60))
        return None

    def idempotency(self, owner: str, key: str) -> dict | None:
        raw = self.r.get(f"{self.p}:idem:{owner}:{key}")
        return json.loads(raw) if raw else None

    def remember_idempotency(self, owner: str, key: str, fingerprint: str, job_id: str) -> bool:
        """Store key -> (fingerprint, job) if new; False when another request stored it first."""
        value = json.dumps({"fingerprint": fingerprint, "job_id": job_id})
        return bool(self.r.set(f"{self.p}:idem:{owner}:{key}", value, nx=True, ex=24 * 3600))

    def forget_idempotency(self, owner: str, key: str, job_id: str) -> None:
        """Drop key -> job when it still names ``job_id`` (a job that was not accepted after all)."""
        name = f"{self.p}:idem:{owner}:{key}"
        seen = self.idempotency(owner, key)
        if seen is not None and seen.get("job_id") == job_id:
            self.r.delete(name)

    # workers
    def beat(self, name: str, info: dict, ttl_s: float, job_id: str | None = None) -> None:
        """One worker heartbeat: its info key (expiring after ``ttl_s``), its score in the live-worker
        set, and the heartbeat_at of the job it runs (the reaper requeues only jobs whose beat is stale)."""
        keys = [self.k_worker(name), self.k_workers] + ([self.k_job(job_id)] if job_id else [])
        self._beat(keys=keys, args=[name, json.dumps(info), max(1, int(ttl_s)), repr(now())])

    def drop_worker(self, name: str) -> None:
        """A worker stopping says goodbye: it is no longer live."""
        pipe = self.r.pipeline()
        pipe.delete(self.k_worker(name))
        pipe.zrem(self.k_workers, name)
        pipe.execute()

    def live_workers(self) -> list[dict]:
        """The workers whose heartbeat key is still there: reads the live-worker set and its members'
        keys (a fixed number of round trips, however many other keys Redis holds). Members whose key
        expired are removed as they are met."""
        names = [_s(n) for n in self.r.zrange(self.k_workers, 0, -1)]
        if not names:
            return []
        raws = self.r.mget([self.k_worker(n) for n in names])
        gone = [n for n, raw in zip(names, raws) if raw is None]
        if gone:
            self.r.zrem(self.k_workers, *gone)
        return [json.loads(raw) for raw in raws if raw is not None]


def _s(value) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)

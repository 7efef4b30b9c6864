-- Jobs: one row per job, metadata only (inputs and results are blobs in object storage).
-- Times are milliseconds since the Unix epoch on the node's clock.
CREATE TABLE jobs (
    id TEXT PRIMARY KEY NOT NULL,
    status TEXT NOT NULL,
    -- What to bake: formats, the bake options as the request's query pairs, the test hook.
    spec TEXT NOT NULL,
    -- Which workers may run it: auto, cpu or gpu (the `device` option).
    device TEXT NOT NULL,
    input_key TEXT,
    input_len BIGINT NOT NULL,
    -- SHA-256 of the input bytes and the spec: Idempotency-Key checks and result reuse.
    request_hash TEXT NOT NULL,
    idempotency_key TEXT UNIQUE,
    -- Claims so far; the attempt number is the fencing token of the claim holding the job.
    attempt BIGINT NOT NULL DEFAULT 0,
    max_attempts BIGINT NOT NULL,
    worker TEXT,
    lease_until BIGINT,
    progress DOUBLE PRECISION NOT NULL DEFAULT 0,
    cancel_requested BIGINT NOT NULL DEFAULT 0,
    -- The problem (RFC 9457 JSON) of a failed or service-cancelled job.
    error TEXT,
    -- The stage report (JSON) and the result blob of a succeeded job.
    report TEXT,
    result_key TEXT,
    result_len BIGINT NOT NULL DEFAULT 0,
    created_ms BIGINT NOT NULL,
    finished_ms BIGINT
);
CREATE INDEX jobs_claim ON jobs (status, created_ms);
CREATE INDEX jobs_request ON jobs (request_hash, status);
CREATE INDEX jobs_finished ON jobs (finished_ms);

-- Nodes: every API and worker node says here, each second, that it is up and what its
-- workers can run, so that any API node can tell whether some worker can take a job.
CREATE TABLE nodes (
    id TEXT PRIMARY KEY NOT NULL,
    role TEXT NOT NULL,
    -- JSON: the devices of its live workers ([{"name", "accepts": ["auto", "cpu"]}]).
    devices TEXT NOT NULL,
    workers BIGINT NOT NULL,
    seen_ms BIGINT NOT NULL
);

-- groundlab results store, schema 1. Times are Unix seconds (REAL).

CREATE TABLE sweeps (
    name        TEXT PRIMARY KEY,
    grid_path   TEXT NOT NULL,
    grid_text   TEXT NOT NULL,
    description TEXT NOT NULL DEFAULT '',
    created_at  REAL NOT NULL,
    updated_at  REAL NOT NULL
);

-- A job is one run spec in one seed slot; its id hashes both and the code version, so one
-- job can belong to several sweeps and is trained once.
CREATE TABLE jobs (
    id            TEXT PRIMARY KEY,
    spec          TEXT NOT NULL,
    arch          TEXT NOT NULL,
    hidden        INTEGER NOT NULL,
    layers        INTEGER NOT NULL,
    heads         INTEGER NOT NULL,
    lr            REAL NOT NULL,
    split         TEXT NOT NULL,
    seed_slot     INTEGER NOT NULL,
    seed          INTEGER NOT NULL,
    status        TEXT NOT NULL DEFAULT 'pending'
                  CHECK (status IN ('pending', 'running', 'completed', 'collapsed', 'failed', 'error')),
    attempts      INTEGER NOT NULL DEFAULT 0,
    crashes       INTEGER NOT NULL DEFAULT 0,
    reason        TEXT,
    worker        INTEGER,
    created_at    REAL NOT NULL,
    started_at    REAL,
    finished_at   REAL,
    steps_done    INTEGER,
    parameters    INTEGER,
    train_seconds REAL,
    eval_seconds  REAL,
    -- The run's result without its per-description rows and curve (those are tables).
    result        TEXT
);

CREATE TABLE sweep_jobs (
    sweep     TEXT NOT NULL REFERENCES sweeps(name) ON DELETE CASCADE,
    job_id    TEXT NOT NULL REFERENCES jobs(id),
    position  INTEGER NOT NULL,
    condition INTEGER NOT NULL,
    PRIMARY KEY (sweep, job_id)
);
CREATE INDEX sweep_jobs_job ON sweep_jobs(job_id);

-- Every dispatch of a job, and how it ended.
CREATE TABLE attempts (
    job_id     TEXT NOT NULL REFERENCES jobs(id),
    attempt    INTEGER NOT NULL,
    worker     INTEGER NOT NULL,
    started_at REAL NOT NULL,
    ended_at   REAL,
    outcome    TEXT,
    detail     TEXT,
    PRIMARY KEY (job_id, attempt)
);

-- The attempts log follows the jobs table: a new attempt number opens an attempt, a result
-- closes it. Triggers keep the two in step without extra round trips per job.
CREATE TRIGGER attempt_opens AFTER UPDATE OF attempts ON jobs
WHEN NEW.attempts > OLD.attempts
BEGIN
    INSERT OR REPLACE INTO attempts (job_id, attempt, worker, started_at)
    VALUES (NEW.id, NEW.attempts, COALESCE(NEW.worker, -1), unixepoch('subsec'));
END;

CREATE TRIGGER attempt_ends_with_result AFTER UPDATE OF status ON jobs
WHEN NEW.status IN ('completed', 'collapsed', 'failed') AND OLD.status NOT IN ('completed', 'collapsed', 'failed')
BEGIN
    UPDATE attempts SET ended_at = NEW.finished_at, outcome = NEW.status
    WHERE job_id = NEW.id AND attempt = NEW.attempts;
END;

-- Macro F1 per group (a category, or a systematic set as a whole) per test set per evaluation.
CREATE TABLE group_results (
    job_id   TEXT NOT NULL REFERENCES jobs(id),
    step     INTEGER NOT NULL,
    test_set TEXT NOT NULL,
    grp      TEXT NOT NULL,
    f1       REAL NOT NULL,
    PRIMARY KEY (job_id, step, test_set, grp)
);

-- The description texts, once each (results refer to them by number).
CREATE TABLE descriptions (
    id       INTEGER PRIMARY KEY,
    text     TEXT NOT NULL UNIQUE,
    category TEXT NOT NULL
);

-- Per-description metrics, one row per (job, evaluation, test set) holding a JSON array of
-- [description id, n_pos, n_neg, accuracy, precision, recall, f1] (null where the
-- reference has NaN): one insert per test set keeps ingest under a millisecond per result.
-- The view below gives one row per description.
CREATE TABLE description_sets (
    job_id   TEXT NOT NULL REFERENCES jobs(id),
    step     INTEGER NOT NULL,
    test_set TEXT NOT NULL,
    metrics  TEXT NOT NULL,
    PRIMARY KEY (job_id, step, test_set)
) WITHOUT ROWID;

CREATE VIEW description_results AS
SELECT s.job_id, s.step, s.test_set,
       d.text AS description, d.category,
       e.value ->> 1 AS n_pos, e.value ->> 2 AS n_neg,
       e.value ->> 3 AS accuracy, e.value ->> 4 AS precision,
       e.value ->> 5 AS recall, e.value ->> 6 AS f1
FROM description_sets s, json_each(s.metrics) e
JOIN descriptions d ON d.id = e.value ->> 0;

CREATE TABLE curves (
    job_id    TEXT NOT NULL REFERENCES jobs(id),
    step      INTEGER NOT NULL,
    loss      REAL NOT NULL,
    accuracy  REAL NOT NULL,
    precision REAL NOT NULL,
    recall    REAL NOT NULL,
    f1        REAL NOT NULL,
    PRIMARY KEY (job_id, step)
);

-- A pipeline's choice of configuration per architecture for a stage, with its rule.
CREATE TABLE selections (
    sweep   TEXT NOT NULL REFERENCES sweeps(name) ON DELETE CASCADE,
    arch    TEXT NOT NULL,
    source  TEXT NOT NULL,
    rule    TEXT NOT NULL,
    hidden  INTEGER NOT NULL,
    layers  INTEGER NOT NULL,
    heads   INTEGER NOT NULL,
    lr      REAL NOT NULL,
    score   REAL NOT NULL,
    n       INTEGER NOT NULL,
    PRIMARY KEY (sweep, arch)
);

PRAGMA user_version = 1;

-- Schema 5: pruning (a grid's [prune] table). A job a pruned sweep stopped at a rung is
-- `pruned`: it keeps its checkpoint, and `rung` / `rung_metric` say where it stopped and
-- what it scored there; a later run of the grid that promotes it resumes it.
--
-- The last rung the job reached, and its own metric there (pruned jobs and promoted ones).
ALTER TABLE jobs ADD COLUMN rung INTEGER;
ALTER TABLE jobs ADD COLUMN rung_metric REAL;

-- SQLite cannot alter a CHECK constraint, and rebuilding the jobs table inside the
-- migration's transaction would break the other tables' foreign keys to it (they can only
-- be switched off outside a transaction). Loosening a CHECK constraint is one of the
-- changes SQLite documents as safe to make by editing the table's definition in place
-- (https://www.sqlite.org/lang_altertable.html, "Making Other Kinds Of Table Schema
-- Changes"): every stored row satisfies the wider constraint. After the edit, RESET
-- reloads this connection's schema (an ADD COLUMN on the stale one would write at the old
-- text's offsets), and the CREATE TABLEs below bump the schema version, so every other
-- connection reloads it too.
PRAGMA writable_schema = ON;
UPDATE sqlite_schema
SET sql = replace(sql, '''failed'', ''error'')', '''failed'', ''error'', ''pruned'')')
WHERE type = 'table' AND name = 'jobs';
PRAGMA writable_schema = RESET;

-- What a job reported at each rung it reached: the training loss and the rung
-- evaluation's F1 per group (JSON object), with the evaluation's M. A job's rungs are facts
-- of its spec, shared by every sweep that lists it.
CREATE TABLE rung_results (
    job_id    TEXT NOT NULL REFERENCES jobs(id),
    rung      INTEGER NOT NULL,
    step      INTEGER NOT NULL,
    loss      REAL NOT NULL,
    mean_f1   REAL NOT NULL,
    by_group  TEXT NOT NULL,
    test_size INTEGER NOT NULL,
    seconds   REAL NOT NULL,
    at        REAL NOT NULL,
    PRIMARY KEY (job_id, rung)
) WITHOUT ROWID;

-- A pruned sweep's decisions: per configuration (its seeds judged together) and rung, the
-- score (the metric's mean over the seeds), its rank among the configurations compared
-- there, how many were compared and how many the rule promoted, and the decision
-- (`promoted`, or `pruned` where the sweep ended with it stopped there).
CREATE TABLE prune_decisions (
    sweep    TEXT NOT NULL REFERENCES sweeps(name) ON DELETE CASCADE,
    config   TEXT NOT NULL,
    rung     INTEGER NOT NULL,
    method   TEXT NOT NULL,
    metric   TEXT NOT NULL,
    score    REAL NOT NULL,
    rank     INTEGER NOT NULL,
    cohort   INTEGER NOT NULL,
    quota    INTEGER NOT NULL,
    decision TEXT NOT NULL CHECK (decision IN ('promoted', 'pruned')),
    jobs     TEXT NOT NULL,
    at       REAL NOT NULL,
    PRIMARY KEY (sweep, config, rung)
);

-- Timing probes for compute estimates (`sweep --dry-run`), per machine: what one run
-- spec's training step and evaluation cost there (`worker check probe`). `shape`: what the
-- rates depend on (the model, the batch sizes, the device, the threads), `workload`: what
-- the evaluation's size depends on (the data config and the evaluation spec).
CREATE TABLE timing_probes (
    machine          TEXT NOT NULL,
    shape            TEXT NOT NULL,
    workload         TEXT NOT NULL,
    train_ms         REAL NOT NULL,
    eval_ms_per_pair REAL NOT NULL,
    eval_pairs       INTEGER NOT NULL,
    rung_pairs       INTEGER,
    params           INTEGER NOT NULL,
    compute          TEXT NOT NULL,
    measured_at      REAL NOT NULL,
    PRIMARY KEY (machine, shape, workload)
) WITHOUT ROWID;

PRAGMA user_version = 5;

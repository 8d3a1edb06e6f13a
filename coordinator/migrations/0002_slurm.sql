-- groundlab results store, schema 2: the Slurm backend's bookkeeping.

-- A submission: the trials one `sweep --backend slurm` sent, split into array tasks
-- ("shards") and submitted as one or more job arrays (each under MaxArraySize). Its
-- directory holds the plan, the batch scripts, the task logs and the result files.
-- `preparing` until every array is submitted, `active` while Slurm may still run its
-- tasks, `ended` once every trial has a result or has been given up on.
CREATE TABLE slurm_submissions (
    id         INTEGER PRIMARY KEY,
    sweep      TEXT NOT NULL REFERENCES sweeps(name),
    dir        TEXT NOT NULL,
    job_name   TEXT NOT NULL,
    trials     INTEGER NOT NULL,
    shards     INTEGER NOT NULL,
    state      TEXT NOT NULL DEFAULT 'preparing'
               CHECK (state IN ('preparing', 'active', 'ended')),
    created_at REAL NOT NULL,
    ended_at   REAL
);

-- The arrays of a submission: array task i runs shard first_shard + i.
CREATE TABLE slurm_arrays (
    submission  INTEGER NOT NULL REFERENCES slurm_submissions(id),
    array_id    TEXT NOT NULL,
    first_shard INTEGER NOT NULL,
    tasks       INTEGER NOT NULL,
    PRIMARY KEY (submission, first_shard)
);

-- Which attempt of which job a submission carries, and in which shard.
CREATE TABLE slurm_trials (
    submission INTEGER NOT NULL REFERENCES slurm_submissions(id),
    job_id     TEXT NOT NULL REFERENCES jobs(id),
    attempt    INTEGER NOT NULL,
    shard      INTEGER NOT NULL,
    PRIMARY KEY (submission, job_id)
);
CREATE INDEX slurm_trials_job ON slurm_trials(job_id);

-- Jobs whose current attempt is out on Slurm: not to be dispatched elsewhere, and not
-- "recovered" by a coordinator that starts while Slurm still runs them.
CREATE VIEW slurm_held AS
SELECT t.job_id, t.attempt, t.submission, t.shard, t.rowid AS seq, s.sweep, s.dir,
       a.array_id, t.shard - a.first_shard AS task
FROM slurm_trials t
JOIN slurm_submissions s ON s.id = t.submission AND s.state != 'ended'
JOIN jobs j ON j.id = t.job_id AND j.attempts = t.attempt AND j.status = 'running'
LEFT JOIN slurm_arrays a ON a.submission = t.submission
     AND t.shard >= a.first_shard AND t.shard < a.first_shard + a.tasks;

PRAGMA user_version = 2;

-- Schema 4: the GPU a running job's worker was given (`sweep --gpus`), for `status`;
-- NULL on CPU workers and Slurm tasks.
ALTER TABLE jobs ADD COLUMN gpu INTEGER;

PRAGMA user_version = 4;

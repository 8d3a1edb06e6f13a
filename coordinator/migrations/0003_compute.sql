-- Schema 3: each result records what computed it (`cpu avx2+fma`, `cpu avx512`, a CUDA
-- device): results are bit-identical only between runs of the same kind.
ALTER TABLE jobs ADD COLUMN compute TEXT;

PRAGMA user_version = 3;

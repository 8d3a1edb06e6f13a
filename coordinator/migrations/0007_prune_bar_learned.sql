-- With each pruning decision's bar, the one-sided p that the bar's seeds' training loss at
-- the rung is below the constant predictor's, H(positive_ratio): whether the bar had
-- learned anything, without which (under `evidence`) nothing stops against it. NULL: no
-- bar, not testable, or a decision stored before this schema.
ALTER TABLE prune_decisions ADD COLUMN bar_p_learned REAL;

PRAGMA user_version = 7;

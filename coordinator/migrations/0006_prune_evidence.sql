-- Each pruning decision outside the rule's top says what it was tested against: the bar
-- (the lowest configuration the rule promoted at that rung), the one-sided Welch p that
-- the configuration's seeds score worse than the bar's (NULL: not testable, fewer than 2
-- seeds or no variance), the one-sided p that the bar's training loss there is below the
-- constant predictor's (that the bar had learned anything), and the grid's `evidence`
-- level the decision acted on (NULL: by rank alone). Decisions stored before this schema
-- have none of them.
ALTER TABLE prune_decisions ADD COLUMN bar TEXT;
ALTER TABLE prune_decisions ADD COLUMN p_worse REAL;
ALTER TABLE prune_decisions ADD COLUMN evidence REAL;
ALTER TABLE prune_decisions ADD COLUMN bar_p_learned REAL;

PRAGMA user_version = 6;

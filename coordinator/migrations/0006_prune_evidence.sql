-- Each pruning decision outside the rule's top says what it was tested against: the bar
-- (the lowest configuration the rule promoted at that rung), the one-sided Welch p that
-- the configuration's seeds score worse than the bar's (NULL: not testable, fewer than 2
-- seeds or no variance), and the grid's `evidence` level the decision acted on (NULL: by
-- rank alone). Decisions stored before this schema have none of the three.
ALTER TABLE prune_decisions ADD COLUMN bar TEXT;
ALTER TABLE prune_decisions ADD COLUMN p_worse REAL;
ALTER TABLE prune_decisions ADD COLUMN evidence REAL;

PRAGMA user_version = 6;

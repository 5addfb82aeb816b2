"""Pure analysis of recorded responses: the paper's metrics (and, later, model fits and tuning rules)."""

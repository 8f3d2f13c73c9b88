"""Physical bounds on the largest recoverable push."""

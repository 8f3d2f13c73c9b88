"""Pictures and videos of results; they draw, they compute nothing."""

"""What the suite concludes: max pushes, Table 1, online vs oracle, detection limits, bounds."""

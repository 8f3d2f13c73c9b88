"""The real foot: ground-wrench read-outs, CoP / tilt / slip checks, validation against +-50 N.m."""

"""Model, push, closed-loop simulation, linearization: the physics every other layer stands on."""

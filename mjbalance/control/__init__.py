"""Controllers behind one interface, the push table, the push estimator and the online rule."""

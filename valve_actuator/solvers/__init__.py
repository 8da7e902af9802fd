"""The solvers: the reference RK4 with event location, the plain-numpy baseline, the fast solver; one set of status codes."""

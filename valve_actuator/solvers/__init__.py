"""The solvers: the reference RK4 with event location, the fast solver, the benchmark baselines (numpy, plain Python, scipy solve_ivp); one set of status codes."""

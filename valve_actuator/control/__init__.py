"""What drives the model: the compiled controller rules, the hybrid loop (Simulator) and the valve-event drive."""

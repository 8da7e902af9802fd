"""valve_actuator: the PZT ratchet valve train of one valve (the paper's Units 1-4)."""

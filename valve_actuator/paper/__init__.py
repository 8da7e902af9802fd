"""The paper study, its figures and the design script (python -m valve_actuator.paper.design)."""

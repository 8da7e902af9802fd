"""The paper's units and the assembled model: parameters (Table 1), state, Units 1-4, rhs, transition rules."""

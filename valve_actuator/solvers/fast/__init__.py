"""The fast solver: exponential integration of the stiff linear part, located events, long quiet steps.

Its parts, by what they do (the method itself is described in :mod:`.etd`):

- :mod:`.etd`: the ETD2RK step and ``advance_etd``, one smooth stretch, with the step constants;
- :mod:`.jacobian`: the linear part A of a mode, by central differences at a canonical point;
- :mod:`.linear_parts`: A and its exponential functions per mode and slider bin, cached in memory and on disk;
- :mod:`.event_loop`: the whole valve event (steps, events, transitions, controller) in one compiled call.
"""

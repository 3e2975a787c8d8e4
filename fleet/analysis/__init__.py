"""The math of a fleet: topology, the exact stability verdict and delay margins, gain
design, the paper check and the simulator (`sim/`).

May import `fleet.control` (the loop it models), `fleet.config` and `fleet.errors`: no I/O
beyond reading a config, no Zenoh.
"""

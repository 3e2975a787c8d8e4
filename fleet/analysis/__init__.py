"""The math of a fleet: topology, the exact stability verdict and delay margins, gain
design, the paper check and the simulator (`sim/`).

May import `fleet.config` and `fleet.errors` only: no I/O beyond reading a config, no Zenoh.
"""

"""The agent on one robot: its loop on the motor board and UWB tag, the online margin
check (arming), real-time scheduling, GC pauses and child-process hygiene.

May import every layer below it (`fleet.recording` and down), `firmware_iface`; not `sim_hw`.
"""

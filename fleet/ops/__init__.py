"""Running and watching a fleet: the local fleet launcher and `fleet demo`, the live
monitor, the PING survey report.

May import every layer below it (`fleet.runtime` and down); it starts the emulator as a
process (`fleet emulate`), never imports `sim_hw`.
"""

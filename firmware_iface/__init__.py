"""Host side of the robots' serial protocols (motor board, UWB tag). No Zenoh in here.

The bottom layer: imports nothing of the project; fleet and sim_hw build on it.
"""

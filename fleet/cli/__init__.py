"""The `fleet` command: one module per command group over a shared `common` leaf.

May import every layer of `fleet`, and `sim_hw` where it starts the emulator.
"""

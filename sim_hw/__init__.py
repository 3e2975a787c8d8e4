"""Emulated robot hardware that speaks the same bytes as the real boards.

Imports only firmware_iface; only `fleet emulate` (fleet.cli) imports it.
"""
